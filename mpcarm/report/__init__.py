"""Reports of closed-loop runs: the paper's Fig. 6."""

from mpcarm.report.figure6 import figure6, figure6_caption, save_figure6

__all__ = ["figure6", "figure6_caption", "save_figure6"]
