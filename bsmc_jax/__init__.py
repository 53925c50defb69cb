"""bsmc_jax: differentiable, batched simulation and gain tuning of backstepping sliding-mode
control (BSMC) for underactuated systems in regular form, in JAX.

Three systems ship: the cart-pendulum of Ullah et al. (2020), the overhead crane and the TORA.
Data flows one way: system (plant, regular form) → control law → closed loop → metrics →
gains file. Layout: ``systems/`` (one module per system), ``control/`` (law, gains,
baselines), ``sim/`` (scenarios, sampler, loop, batches), ``metrics/`` (stored and streamed),
``io/`` (files), ``cli/`` (the ``bsmc`` command).
"""

import importlib.metadata

from .control.baselines import LQR as LQR
from .control.baselines import SMC as SMC
from .control.baselines import linearize as linearize
from .control.baselines import lqr_gain as lqr_gain
from .control.baselines import smc_surface as smc_surface
from .control.bsmc import BSMC as BSMC
from .control.bsmc import SWITCHING_KINDS as SWITCHING_KINDS
from .control.bsmc import VARIANTS as VARIANTS
from .control.bsmc import ControlOutput as ControlOutput
from .control.bsmc import bsmc_control as bsmc_control
from .control.bsmc import switching as switching
from .control.gains import Gains as Gains
from .control.gains import ScheduledGains as ScheduledGains
from .control.gains import validate_gains as validate_gains
from .control.gains import validate_schedule as validate_schedule
from .io.files import atomic_write_bytes as atomic_write_bytes
from .io.files import read_json as read_json
from .io.gains_file import GainsFile as GainsFile
from .io.gains_file import GainsFileError as GainsFileError
from .io.gains_file import load_gains_file as load_gains_file
from .io.gains_file import parse_gains_json as parse_gains_json
from .io.gains_file import save_gains_file as save_gains_file
from .metrics.accumulators import InputAccumulator as InputAccumulator
from .metrics.accumulators import Settling as Settling
from .metrics.accumulators import SoftSettling as SoftSettling
from .metrics.accumulators import input_init as input_init
from .metrics.accumulators import input_readout as input_readout
from .metrics.accumulators import input_update as input_update
from .metrics.accumulators import settling_hard as settling_hard
from .metrics.accumulators import settling_init as settling_init
from .metrics.accumulators import settling_soft as settling_soft
from .metrics.accumulators import settling_update as settling_update
from .metrics.signal import InputMetrics as InputMetrics
from .metrics.signal import SignalMetrics as SignalMetrics
from .metrics.signal import TrajectoryMetrics as TrajectoryMetrics
from .metrics.signal import input_metrics as input_metrics
from .metrics.signal import signal_metrics as signal_metrics
from .metrics.signal import trajectory_metrics as trajectory_metrics
from .metrics.streaming import StreamResult as StreamResult
from .metrics.streaming import stream_metrics as stream_metrics
from .sim.batch import BatchResult as BatchResult
from .sim.batch import batch_result_from_chunks as batch_result_from_chunks
from .sim.batch import metric_columns as metric_columns
from .sim.batch import scenario_columns as scenario_columns
from .sim.batch import scenario_from_columns as scenario_from_columns
from .sim.batch import simulate_batch as simulate_batch
from .sim.batch import summarize as summarize
from .sim.loop import MODES as MODES
from .sim.loop import STATUS_HELP as STATUS_HELP
from .sim.loop import Carry as Carry
from .sim.loop import Features as Features
from .sim.loop import Limits as Limits
from .sim.loop import Sample as Sample
from .sim.loop import Status as Status
from .sim.loop import Trajectory as Trajectory
from .sim.loop import check_limits as check_limits
from .sim.loop import check_scenario as check_scenario
from .sim.loop import closed_loop as closed_loop
from .sim.loop import final_status as final_status
from .sim.loop import num_steps as num_steps
from .sim.loop import rk4_step as rk4_step
from .sim.loop import scenario_features as scenario_features
from .sim.loop import simulate as simulate
from .sim.sampler import ScenarioRanges as ScenarioRanges
from .sim.sampler import default_ranges as default_ranges
from .sim.sampler import load_ranges as load_ranges
from .sim.sampler import parse_ranges as parse_ranges
from .sim.sampler import range_names as range_names
from .sim.sampler import sample_scenarios as sample_scenarios
from .sim.scenario import Scenario as Scenario
from .systems import SYSTEMS as SYSTEMS
from .systems import CartPole as CartPole
from .systems import CartPoleParams as CartPoleParams
from .systems import Crane as Crane
from .systems import CraneParams as CraneParams
from .systems import Output as Output
from .systems import ParamError as ParamError
from .systems import System as System
from .systems import Tora as Tora
from .systems import ToraParams as ToraParams
from .systems import get_system as get_system
from .systems import system_class as system_class
from .systems.cart_pole import cart_pole_dynamics as cart_pole_dynamics
from .systems.cart_pole import paper_scenario as paper_scenario
from .systems.cart_pole import total_energy as total_energy

try:
    __version__ = importlib.metadata.version("bsmc_jax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
