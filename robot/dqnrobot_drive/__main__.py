"""``python -m dqnrobot_drive``: the ``dqnrobot-drive`` command."""

from __future__ import annotations

import sys

from dqnrobot_drive.cli import main

sys.exit(main())
