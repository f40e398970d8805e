"""The benchmarks `dqnrobot bench` runs: ``env`` (the world), ``train`` (the update against its
yardstick and the measured ceiling, the loop, the memory: train.py, with update.py, ceiling.py,
memory.py, yardstick.py and table.py), ``verify`` (the kernels against the operators)."""
