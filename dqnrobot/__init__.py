"""dqnrobot: a replication of Sasaki, Horiuchi & Kato (2017), a two-wheeled robot learning a
figure-8 road by Deep Q-Network.

Importing the package registers two gymnasium ids by entry-point string (nothing of the world is
imported until an env is made):

* ``dqnrobot/Figure8-v0``: the training course;
* ``dqnrobot/Concave-v0``: the generalisation course;
* ``dqnrobot/Figure8-3D-v0``, ``dqnrobot/Concave-3D-v0``: the same courses in the second,
  independent world, pybullet's 3D bodies and renderer (``world="pybullet"``, issue 35).

Both give the paper's state in the world a run trains in (RobotEnv's defaults: the camera,
restart and reward keys of ``experiments/paper.toml``; RobotEnv keywords override them), like
:func:`dqnrobot.experiment.envs.make_run_env`: RobotEnv -> TimeLimit -> GrayscaleObservation ->
FrameStackObservation(2), observations (2, 30, 50) uint8, e.g.
``gymnasium.make("dqnrobot/Figure8-v0", camera="nobody", max_episode_steps=300)``.
"""

from gymnasium.envs.registration import WrapperSpec, register, registry

_PAPER_WRAPPERS = (
    WrapperSpec(
        "GrayscaleObservation", "gymnasium.wrappers:GrayscaleObservation", {"keep_dim": False}
    ),
    WrapperSpec(
        "FrameStackObservation",
        "gymnasium.wrappers:FrameStackObservation",
        {"stack_size": 2, "padding_type": "reset"},
    ),
)

for _id, _kwargs in (
    ("dqnrobot/Figure8-v0", {"track": "figure8"}),
    ("dqnrobot/Concave-v0", {"track": "concave"}),
    ("dqnrobot/Figure8-3D-v0", {"track": "figure8", "world": "pybullet"}),
    ("dqnrobot/Concave-3D-v0", {"track": "concave", "world": "pybullet"}),
):
    if _id not in registry:  # a reload must not warn about re-registering
        register(
            id=_id,
            entry_point="dqnrobot.env:RobotEnv",
            kwargs=_kwargs,
            max_episode_steps=1000,
            additional_wrappers=_PAPER_WRAPPERS,
        )
