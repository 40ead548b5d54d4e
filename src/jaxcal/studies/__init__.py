"""Simulated problems and the Monte Carlo study of Li, Wang & Wu (2010), Figure 1."""

from ._montecarlo import STUDY_METHODS as STUDY_METHODS
from ._montecarlo import STUDY_METRICS as STUDY_METRICS
from ._montecarlo import StudyResult as StudyResult
from ._montecarlo import pose_errors as pose_errors
from ._montecarlo import run_study as run_study
from ._montecarlo import study_problems as study_problems
from ._plot import plot_figure1 as plot_figure1
from ._simulate import NO_NOISE as NO_NOISE
from ._simulate import PAPER_NOISE as PAPER_NOISE
from ._simulate import NoiseModel as NoiseModel
from ._simulate import SimulatedProblem as SimulatedProblem
from ._simulate import perturb_poses as perturb_poses
from ._simulate import simulate_batch as simulate_batch
from ._simulate import simulate_problem as simulate_problem
