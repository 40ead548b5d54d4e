"""Simulated problems and the Monte Carlo study of Li, Wang & Wu (2010), Figure 1.

Modules: ``_simulate`` (synthetic problems and pose noise), ``_problems`` (a study's trials),
``_methods`` (the solvers by name), ``_errors`` (the error metrics), ``_executor`` (devices
and compiled programs), ``_runner`` (:func:`run_study`), ``_result`` (:class:`StudyResult`)
and ``_plot`` (:func:`plot_figure1`). ``notebooks/reproduce_li2010.py`` runs the study.
"""

from ._errors import STUDY_METRICS as STUDY_METRICS
from ._errors import pose_errors as pose_errors
from ._methods import STUDY_METHODS as STUDY_METHODS
from ._methods import study_function as study_function
from ._plot import plot_figure1 as plot_figure1
from ._problems import study_problems as study_problems
from ._result import StudyResult as StudyResult
from ._runner import run_study as run_study
from ._simulate import NO_NOISE as NO_NOISE
from ._simulate import PAPER_NOISE as PAPER_NOISE
from ._simulate import NoiseModel as NoiseModel
from ._simulate import SimulatedProblem as SimulatedProblem
from ._simulate import perturb_poses as perturb_poses
from ._simulate import simulate_batch as simulate_batch
from ._simulate import simulate_problem as simulate_problem
