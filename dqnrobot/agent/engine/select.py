"""Which engine a run gets on this machine: ``precision = "auto"`` resolved by what the CPU
computes natively.

    "auto"       -> "bf16" where the bf16 engine's update by hand runs (AMX-BF16 tiles, and its
                    kernels built and matching torch's bits here): measured 9-12x faster than
                    plain fp32 there (docs/choices/speed.md, ``dqnrobot bench train``);
                 -> "fp32-fast" everywhere else: AVX2 / AVX-512 without AMX, aarch64, CPUs with
                    AVX512-BF16 or ARM BF16 but no AMX (the bf16 engine would run there by
                    autograd over oneDNN's bf16 operators, a path never measured faster than
                    fp32 on such a CPU, so it is not chosen for the user), and any machine
                    without a C++ compiler;
                 -> "fp32" (the plain engine) on a GPU.
    "bf16"       the bf16 CPU engine, forced (on a CPU without native bf16 it is emulated and
                 several times slower than fp32: one warning line says so);
    "fp32-fast"  the fp32 CPU engine, forced;
    "fp32"       the plain PyTorch engine, the reference.

What the CPU has comes from engine/cpuinfo.py, where the ISA caps that oneDNN and ATen honour
(``ONEDNN_MAX_CPU_ISA``, ``ATEN_CPU_CAPABILITY``) and ``DQNROBOT_AMX=0`` count as the CPU lacking
what they cap, so an AMX machine can exercise the choice an AVX2 machine makes.
"""

from __future__ import annotations

from dataclasses import dataclass

from dqnrobot.agent.engine.cpuinfo import cpu_features

#: ``config.precision`` values: the machine's choice, the bf16 CPU engine, the fp32 CPU engine,
#: the plain PyTorch reference.
PRECISIONS = ("auto", "bf16", "fp32-fast", "fp32")
#: What "auto" may resolve to.
RESOLVED = ("bf16", "fp32-fast", "fp32")


@dataclass(frozen=True)
class Resolution:
    """The engine a precision request gets here.

    Attributes:
        precision: one of :data:`RESOLVED`.
        requested: what the config asked for.
        why: one line: the features or the request that decided.
    """

    precision: str
    requested: str
    why: str


def native_bf16_update() -> tuple[bool, str]:
    """Whether the bf16 engine's update by hand runs here, and why (not)."""
    have = cpu_features()
    if not have["AMX-BF16"]:
        native = [n for n in ("AVX512-BF16", "ARM-BF16") if have[n]]
        if native:
            return False, (
                f"{' and '.join(native)} but no AMX-BF16: the bf16 engine would run by autograd "
                "over bf16 operators, never measured faster than fp32 on such a CPU"
            )
        return False, "no native bf16 instructions (AMX-BF16, AVX512-BF16, ARM-BF16)"
    from dqnrobot.agent.engine import checks
    from dqnrobot.agent.engine.cpu import BY_HAND_KERNELS

    if not checks.ok(*BY_HAND_KERNELS):
        results = checks.check_results()
        failed = [f"{n}: {results.get(n)}" for n in BY_HAND_KERNELS if results.get(n) != "ok"]
        return False, f"AMX-BF16, but the bf16 kernels do not run here ({'; '.join(failed)})"
    return True, "AMX-BF16 with the bf16 kernels built and matching torch's bits here"


def resolve_precision(requested: str, device_type: str = "cpu") -> Resolution:
    """The precision ``requested`` runs with on this machine (see the module's docstring).

    Args:
        requested: ``config.precision``, one of :data:`PRECISIONS`.
        device_type: ``"cpu"`` or ``"cuda"``.

    Raises:
        ValueError: an unknown precision.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"precision = {requested!r}; choose one of {', '.join(PRECISIONS)}")
    if requested != "auto":
        return Resolution(requested, requested, f"precision = {requested!r} in the config")
    if device_type != "cpu":
        return Resolution("fp32", requested, f"a {device_type} device: the plain fp32 engine")
    native, why = native_bf16_update()
    return Resolution("bf16" if native else "fp32-fast", requested, why)
