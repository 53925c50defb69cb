"""bsmc_jax: differentiable, batched simulation and gain tuning of backstepping sliding-mode
control (BSMC) for underactuated systems in regular form, in JAX.

The first system is the cart-pendulum of Ullah et al. (2020). Data flows one way:
plant → regular form → control law → simulator → metrics → gains file.
"""

import importlib.metadata

from ._baselines import LQR as LQR
from ._baselines import SMC as SMC
from ._baselines import linearize as linearize
from ._baselines import lqr_gain as lqr_gain
from ._baselines import smc_surface as smc_surface
from ._batch import BatchResult as BatchResult
from ._batch import batch_result_from_chunks as batch_result_from_chunks
from ._batch import metric_columns as metric_columns
from ._batch import scenario_columns as scenario_columns
from ._batch import scenario_from_columns as scenario_from_columns
from ._batch import simulate_batch as simulate_batch
from ._batch import summarize as summarize
from ._controller import BSMC as BSMC
from ._controller import SWITCHING_KINDS as SWITCHING_KINDS
from ._controller import VARIANTS as VARIANTS
from ._controller import ControlOutput as ControlOutput
from ._controller import bsmc_control as bsmc_control
from ._controller import switching as switching
from ._gains import Gains as Gains
from ._gains import validate_gains as validate_gains
from ._gains_file import GainsFile as GainsFile
from ._gains_file import GainsFileError as GainsFileError
from ._gains_file import load_gains_file as load_gains_file
from ._gains_file import parse_gains_json as parse_gains_json
from ._gains_file import save_gains_file as save_gains_file
from ._io import atomic_write_bytes as atomic_write_bytes
from ._metrics import InputMetrics as InputMetrics
from ._metrics import SignalMetrics as SignalMetrics
from ._metrics import TrajectoryMetrics as TrajectoryMetrics
from ._metrics import input_metrics as input_metrics
from ._metrics import signal_metrics as signal_metrics
from ._metrics import trajectory_metrics as trajectory_metrics
from ._plant import CartPoleParams as CartPoleParams
from ._plant import cart_pole_dynamics as cart_pole_dynamics
from ._plant import total_energy as total_energy
from ._regular_form import CartPoleRegularForm as CartPoleRegularForm
from ._regular_form import RegularForm as RegularForm
from ._sampler import ScenarioRanges as ScenarioRanges
from ._sampler import load_ranges as load_ranges
from ._sampler import parse_ranges as parse_ranges
from ._sampler import sample_scenarios as sample_scenarios
from ._scenario import Scenario as Scenario
from ._scenario import paper_scenario as paper_scenario
from ._simulate import MODES as MODES
from ._simulate import Trajectory as Trajectory
from ._simulate import num_steps as num_steps
from ._simulate import rk4_step as rk4_step
from ._simulate import simulate as simulate
from ._streaming import StreamResult as StreamResult
from ._streaming import stream_metrics as stream_metrics

try:
    __version__ = importlib.metadata.version("bsmc_jax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
