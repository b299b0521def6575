"""State-based scripted experts: robosuite tasks (OSC_POSE actions, one module per task) and every MetaWorld
task (MetaWorld's own scripted policies, registered when MetaWorld is installed)."""

from dp4rl.envs.experts.base import EXPERTS, ScriptedExpert, make_expert, register_expert
from dp4rl.envs.experts.door import DoorExpert
from dp4rl.envs.experts.expert_action import EXPERT_ACTION, ExpertAction, expert_env, follow_expert
from dp4rl.envs.experts.lift import LiftExpert
from dp4rl.envs.experts.metaworld import MetaWorldExpert
from dp4rl.envs.experts.pick_place_can import PickPlaceCanExpert
from dp4rl.envs.experts.stack import StackExpert

__all__ = [
    "EXPERTS",
    "EXPERT_ACTION",
    "DoorExpert",
    "ExpertAction",
    "LiftExpert",
    "MetaWorldExpert",
    "PickPlaceCanExpert",
    "ScriptedExpert",
    "StackExpert",
    "expert_env",
    "follow_expert",
    "make_expert",
    "register_expert",
]
