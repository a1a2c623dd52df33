"""MuJoCo / MJX twin of the brace: an independent cross-check of the JAX dynamics (issue 5).

`python -m jaxbrace.twin` regenerates results/mujoco/. See mjcf.py for what the model has
and leaves out, simulate.py for the torso coupling, limbs.py for the rigid-limb variant
(cylinder and piston bodies), fe_torso.py for the flexcomp torso.
"""

from .convert import q_to_qpos as q_to_qpos
from .convert import qacc_to_qdd as qacc_to_qdd
from .convert import qd_to_qvel as qd_to_qvel
from .convert import qpos_to_q as qpos_to_q
from .convert import qvel_to_qd as qvel_to_qd
from .convert import state_from_mujoco as state_from_mujoco
from .convert import torso_world_wrench as torso_world_wrench
from .convert import torso_xfrc as torso_xfrc
from .mjcf import brace_mjcf as brace_mjcf
from .mjcf import build_model as build_model
from .mjcf import massless_limbs as massless_limbs
from .limbs import RigidLimbModel as RigidLimbModel
from .limbs import rigid_limb_forward_dynamics as rigid_limb_forward_dynamics
from .limbs import rigid_limb_mjcf as rigid_limb_mjcf
from .limbs import rigid_limb_rollout as rigid_limb_rollout
from .simulate import TORSO_MODES as TORSO_MODES
from .simulate import TorsoCallback as TorsoCallback
from .simulate import get_state as get_state
from .simulate import jax_closed_loop as jax_closed_loop
from .simulate import leg_pd_policy as leg_pd_policy
from .simulate import mjx_batched_rollout as mjx_batched_rollout
from .simulate import mjx_model as mjx_model
from .simulate import mjx_rollout as mjx_rollout
from .simulate import mjx_step as mjx_step
from .simulate import mujoco_closed_loop as mujoco_closed_loop
from .simulate import mujoco_forward_dynamics as mujoco_forward_dynamics
from .simulate import mujoco_rollout as mujoco_rollout
from .simulate import set_state as set_state
