"""Cutting path planning: frames, smoothing, interference, leads, cycle time, planner."""

from aligner_engine.toolpath.planner import ToolPath, ToolpathConfig, plan_toolpath

__all__ = ["ToolPath", "ToolpathConfig", "plan_toolpath"]
