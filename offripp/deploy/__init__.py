"""Put a trained planner on a robot: online planning in metres, a torch-free ONNX runtime,
a planning service and a robot-in-the-loop simulation (docs/deploy.md).

Importing this package does not import torch: :class:`OnlinePlanner` with ``greedy``,
``raor`` or an ``onnx:PATH`` model runs on numpy, scipy and onnxruntime alone
(``pip install 'offripp[deploy]'``). Network planners from ``.pt`` checkpoints
(``catnipp:``, ``bc:``, ``offripp:``) import torch when they are built.
"""

from offripp.deploy.arena import Arena, DeployError
from offripp.deploy.belief import RobotBelief
from offripp.deploy.online import READING_POLICIES, Decision, MissionConfig, OnlinePlanner

__all__ = ["Arena", "Decision", "DeployError", "MissionConfig", "OnlinePlanner", "READING_POLICIES", "RobotBelief"]
