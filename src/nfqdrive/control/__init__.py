"""Speed controllers behind one call protocol: integrating-output NFQ, PID, the shared task."""

from nfqdrive.control.base import SpeedController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig

__all__ = ["SpeedController", "SpeedTask", "SpeedTaskConfig"]
