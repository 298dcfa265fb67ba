"""Reports of closed-loop runs.

The paper's Fig. 6 (:mod:`~mpcarm.report.figure6`), the 3-D view (:mod:`~mpcarm.report.view`), the
run's report page (:mod:`~mpcarm.report.run_report`) and the pages' shared style and table sorting
(:mod:`~mpcarm.report.page`).
"""

from mpcarm.report.figure6 import figure6, figure6_caption, save_figure6

__all__ = ["figure6", "figure6_caption", "save_figure6"]
