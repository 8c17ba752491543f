"""Neural networks: the CAtNIPP attention trunk and its heads (pointer, value, Q)."""

from offripp.nets.batch import observations_to_input
from offripp.nets.catnipp import (CatnippNet, CatnippTrunk, MultiHeadAttention, NetInput, PointerHead, QHead,
                                  TrunkOutput, ValueHead)

__all__ = ["CatnippNet", "CatnippTrunk", "MultiHeadAttention", "NetInput", "PointerHead", "QHead",
           "TrunkOutput", "ValueHead", "observations_to_input"]
