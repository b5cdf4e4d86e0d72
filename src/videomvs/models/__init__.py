"""DeepVideoMVS networks: MnasNet features, FPN, cost-volume encoder/decoder, ConvLSTM, PairNet and FusionNet."""

from videomvs.models.decoder import DepthOutput
from videomvs.models.networks import ArchConfig, FusionNet, FusionState, NetworkOutput, PairNet, build_network

__all__ = ["ArchConfig", "DepthOutput", "FusionNet", "FusionState", "NetworkOutput", "PairNet", "build_network"]
