"""The robot side: frame sources, the JPEG camera thread, turn scripts, expression executors and
the head-turning hook, speaking the native protocol (NativeLink) or the HumanoidVLE one
(CompatRobot). Torch-free."""

from .compat_robot import CompatRobot, CompatRobotOptions
from .executor import AmecaExecutor, ExpressionExecutor, HeadTurner, LoggingExecutor
from .link import LinkOptions, NativeLink, RequestError, RequestTimeout
from .robot import RobotClient, RobotReport, TurnOutcome

__all__ = ["AmecaExecutor", "CompatRobot", "CompatRobotOptions", "ExpressionExecutor", "HeadTurner",
           "LinkOptions", "LoggingExecutor", "NativeLink", "RequestError", "RequestTimeout", "RobotClient",
           "RobotReport", "TurnOutcome"]
