"""tetraloc pipelines: simulation sweep, file and live pipelines, sonar, and the CLI.

Data flows one way: capture -> ``dsp`` -> ``solver`` -> ``pipelines``.
"""

from .sweep import PAPER_DISTANCES_M, SweepResult, SweepRow, plot_sweep, run_sweep

__version__ = "0.1.0"

__all__ = ["run_sweep", "plot_sweep", "SweepResult", "SweepRow", "PAPER_DISTANCES_M", "__version__"]
