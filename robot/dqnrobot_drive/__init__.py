"""The robot-side driver of dqnrobot: capture -> preprocess -> greedy action -> wheels.

A network exported by ``dqnrobot export`` (``policy.onnx`` and ``policy.json``) drives a
two-wheeled robot from its camera, needing only onnxruntime, OpenCV and numpy (and gpiozero for
the motors of a Raspberry Pi):

* :mod:`.policy`: the exported network and what its JSON says (actions, camera, preprocessing);
* :mod:`.preprocess`: a camera image -> the network's 50 x 30 gray frame, two of them stacked;
* :mod:`.cameras`: where images come from (a USB camera, picamera2, recorded frames);
* :mod:`.motors`: where actions go (gpiozero's ``Robot``/``PhaseEnableRobot``, or a dry run);
* :mod:`.drive`: the loop; :mod:`.cli`: the ``dqnrobot-drive`` command; :mod:`.bench`: its
  per-step latency.

docs/robot.md (in the dqnrobot repository) says how to build the robot and its course.
"""

from __future__ import annotations

__version__ = "0.1.0"
