"""jaxbrace: differentiable dynamics and interaction control of a robotic scoliosis brace.

Three stacked 6-6 Stewart-Gough platforms (four rings, 18 linear actuators), after
Farhadiyadkuri & Zhang. Importing jaxbrace turns on float64 (physics needs it).

Coordinates: q (18,) = rings B, C, D x [displacement of the ring origin (m), rotation
vector (rad)] relative to the home pose of Table 2; qd = dq/dt (see `_types.py`).
"""

import jax

jax.config.update("jax_enable_x64", True)

# Types
from ._types import Brace as Brace
from ._types import State as State
from ._types import Torso as Torso

# Configs
from ._config import CONFIG_DIR as CONFIG_DIR
from ._config import ConfigError as ConfigError
from ._config import ConfigWarning as ConfigWarning
from ._config import config_paths as config_paths
from ._config import load_scenario_dict as load_scenario_dict
from ._loading import load_config as load_config
from ._loading import load_torso as load_torso

# Kinematics
from ._kinematics import FK_CONVERGED as FK_CONVERGED
from ._kinematics import FK_NOT_CONVERGED as FK_NOT_CONVERGED
from ._kinematics import FK_SINGULAR as FK_SINGULAR
from ._kinematics import FKResult as FKResult
from ._kinematics import attachment_points as attachment_points
from ._kinematics import forward_kinematics as forward_kinematics
from ._kinematics import jacobian as jacobian
from ._kinematics import leg_directions as leg_directions
from ._kinematics import leg_lengths as leg_lengths
from ._kinematics import platform_condition_numbers as platform_condition_numbers
from ._kinematics import ring_poses as ring_poses

# Dynamics
from ._dynamics import centre_of_mass_positions as centre_of_mass_positions
from ._dynamics import coriolis_forces as coriolis_forces
from ._dynamics import coriolis_matrix as coriolis_matrix
from ._dynamics import gravity_forces as gravity_forces
from ._dynamics import kinetic_energy as kinetic_energy
from ._dynamics import mass_matrix as mass_matrix
from ._dynamics import potential_energy as potential_energy
from ._eom import forward_dynamics as forward_dynamics
from ._eom import generalized_inverse_dynamics as generalized_inverse_dynamics
from ._eom import inverse_dynamics as inverse_dynamics
from ._eom import total_energy as total_energy
from ._torso import torso_energy as torso_energy
from ._torso import torso_wrench as torso_wrench

# Stability of the open loop
from ._stability import linearize as linearize
from ._stability import open_loop_growth_rate as open_loop_growth_rate

# Controllers and the closed loop
from ._control import CONTROLLERS as CONTROLLERS
from ._control import X_INDICES as X_INDICES
from ._control import AdmittanceState as AdmittanceState
from ._control import ControllerParams as ControllerParams
from ._control import admittance_step as admittance_step
from ._control import idc_generalized_force as idc_generalized_force
from ._control import npic_desired_force as npic_desired_force
from ._control import with_npic_gains as with_npic_gains
from ._eom import DynamicsTerms as DynamicsTerms
from ._eom import dynamics_terms as dynamics_terms
from ._eom import forward_dynamics_from_terms as forward_dynamics_from_terms
from ._loading import ControllerConfig as ControllerConfig
from ._loading import ControllerOptions as ControllerOptions
from ._loading import Setup as Setup
from ._loading import load_controller as load_controller
from ._loading import load_setup as load_setup
from ._loading import load_params as load_params
from ._loading import load_scenario as load_scenario
from ._metrics import CONTACT_AREA_M2 as CONTACT_AREA_M2
from ._metrics import Metrics as Metrics
from ._metrics import compute_metrics as compute_metrics
from ._rls import RLSParams as RLSParams
from ._rls import RLSState as RLSState
from ._rls import rls_init as rls_init
from ._rls import rls_update as rls_update
from ._types import STATUS_DIVERGED as STATUS_DIVERGED
from ._types import STATUS_LIMIT as STATUS_LIMIT
from ._types import STATUS_NAMES as STATUS_NAMES
from ._types import STATUS_OK as STATUS_OK
from ._types import FLAG_DIVERGED as FLAG_DIVERGED
from ._types import FLAG_ESTIMATOR_PINNED as FLAG_ESTIMATOR_PINNED
from ._types import FLAG_ESTIMATOR_UNPHYSICAL as FLAG_ESTIMATOR_UNPHYSICAL
from ._types import FLAG_FORCE_LIMIT as FLAG_FORCE_LIMIT
from ._types import FLAG_NAMES as FLAG_NAMES
from ._types import combine_flags as combine_flags
from ._types import FLAG_NONFINITE_METRIC as FLAG_NONFINITE_METRIC
from ._types import FLAG_PRESSURE_LIMIT as FLAG_PRESSURE_LIMIT
from ._types import FLAG_SAFETY_STOP as FLAG_SAFETY_STOP
from ._types import FLAG_SATURATED as FLAG_SATURATED
from ._types import FLAG_SENSOR_FAULT as FLAG_SENSOR_FAULT
from ._types import FLAG_STROKE_LIMIT as FLAG_STROKE_LIMIT
from ._types import FLAG_TRACKING_FAULT as FLAG_TRACKING_FAULT
from ._types import INVALID_FLAGS as INVALID_FLAGS
from ._types import flag_names as flag_names
from ._metrics import is_valid as is_valid
from ._trajectory import PAPER_DISPLACEMENT as PAPER_DISPLACEMENT
from ._trajectory import Reference as Reference
from ._trajectory import make_reference as make_reference
from ._simulate import Scenario as Scenario
from ._simulate import SimParams as SimParams
from ._types import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._simulate import simulate_trajectory as simulate_trajectory
from ._control import Command as Command
from ._control import Controller as Controller
from ._control import ControllerModel as ControllerModel
from ._control import ControllerState as ControllerState
from ._control import controller_init as controller_init
from ._control import controller_step as controller_step
from ._closed_loop import ClosedLoopRun as ClosedLoopRun
from ._simulate import control_init as control_init
from ._simulate import control_period as control_period
from ._simulate import make_controller as make_controller
from ._simulate import perfect_model as perfect_model
from ._closed_loop import run_closed_loop as run_closed_loop
from ._simulate import loop_init as loop_init
from ._simulate import loop_step as loop_step

# Safety monitor and injected faults
from ._safety import DEFAULT_MAX_PRESSURE_KPA as DEFAULT_MAX_PRESSURE_KPA
from ._safety import SafetyParams as SafetyParams
from ._safety import SafetyState as SafetyState
from ._safety import default_safety as default_safety
from ._safety import safety_init as safety_init
from ._safety import safety_update as safety_update
from ._faults import Faults as Faults
from ._faults import FaultState as FaultState
from ._faults import no_faults as no_faults
from ._simulate import GuardState as GuardState
from ._simulate import guard_init as guard_init

# The measurement boundary: sensors and plants
from ._sensors import ChannelParams as ChannelParams
from ._sensors import SensorLayout as SensorLayout
from ._sensors import SensorNoise as SensorNoise
from ._sensors import SensorParams as SensorParams
from ._sensors import SensorState as SensorState
from ._sensors import Signals as Signals
from ._sensors import ideal_channel as ideal_channel
from ._sensors import ideal_sensors as ideal_sensors
from ._sensors import lowpass_alpha as lowpass_alpha
from ._sensors import sense as sense
from ._sensors import sensor_init as sensor_init
from ._sensors import sensor_key as sensor_key
from ._sensors import sensor_noise as sensor_noise
from ._loading import Sensors as Sensors
from ._loading import load_sensors as load_sensors
from ._loading import load_safety as load_safety
from ._plants import FEPlant as FEPlant
from ._plants import JaxPlant as JaxPlant
from ._plants import MujocoPlant as MujocoPlant
from ._plants import PlantState as PlantState
from ._plants import jax_plant_init as jax_plant_init
from ._plants import jax_plant_step as jax_plant_step

# Simulation
from ._integrate import INTEGRATORS as INTEGRATORS
from ._integrate import rollout as rollout
from ._integrate import step as step
from ._trajectory import cubic_trajectory as cubic_trajectory

# Patient identification (per ring [M, C, K] of the torso in x) and per-patient feedforward
from ._control import feedforward_force as feedforward_force
from ._identification import IDENTIFIABLE_REL_STDERR as IDENTIFIABLE_REL_STDERR
from ._identification import PARAMETER_NAMES as PARAMETER_NAMES
from ._identification import CalibrationRecord as CalibrationRecord
from ._identification import Identification as Identification
from ._identification import TorsoRLSState as TorsoRLSState
from ._identification import calibration_record as calibration_record
from ._identification import eq40_wrench as eq40_wrench
from ._identification import fisher_information as fisher_information
from ._identification import identify_eq40 as identify_eq40
from ._identification import identify_least_squares as identify_least_squares
from ._identification import identify_output_error as identify_output_error
from ._identification import identify_rls as identify_rls
from ._identification import OUTPUT_ERROR_METHODS as OUTPUT_ERROR_METHODS
from ._identification import output_error_loss as output_error_loss
from ._identification import predicted_force as predicted_force
from ._identification import regressor as regressor
from ._patient_tuning import TuningResult as TuningResult
from ._patient_tuning import TuningTargets as TuningTargets
from ._patient_tuning import identified_model as identified_model
from ._patient_tuning import tune_feedforward as tune_feedforward
from ._patient_tuning import tuned_controller as tuned_controller
from ._patient_tuning import tuning_loss as tuning_loss
from ._patient_tuning import tuning_terms as tuning_terms
from ._identification import torso_rls_init as torso_rls_init
from ._identification import torso_rls_update as torso_rls_update
from ._identification import with_torso_x as with_torso_x

# Linear algebra and devices
from ._linalg import solve as solve
from ._linalg import solve_spd as solve_spd
from ._devices import batch_sharding as batch_sharding
from ._devices import broadcast_from_first as broadcast_from_first
from ._devices import gather as gather
from ._devices import init_distributed as init_distributed
from ._devices import replicated as replicated
from ._devices import shard_batch as shard_batch
from ._devices import use_cpu_devices as use_cpu_devices
from ._devices import use_compile_cache as use_compile_cache
from ._devices import use_fast_compile as use_fast_compile
from ._devices import rollout_compiler_options as rollout_compiler_options
from ._devices import rollout_one_kernel as rollout_one_kernel
from ._minor_batch import vmap_minor as vmap_minor
from ._minor_batch import vmap_varying as vmap_varying
