"""Neural networks: the CAtNIPP attention trunk and its heads (pointer, value, Q), in a light
and a fruit3d variant."""

from offripp.nets.batch import observations_to_input
from offripp.nets.catnipp import (ARCHITECTURES, TASK_NETWORKS, Catnipp3DNet, CatnippNet, CatnippTrunk,
                                  MultiHeadAttention, NetInput, PointerHead, QHead, TrunkOutput, ValueHead)

__all__ = ["ARCHITECTURES", "TASK_NETWORKS", "Catnipp3DNet", "CatnippNet", "CatnippTrunk", "MultiHeadAttention",
           "NetInput", "PointerHead", "QHead", "TrunkOutput", "ValueHead", "observations_to_input"]
