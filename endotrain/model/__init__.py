"""The motion policy's network: pair encoder, state encoder, gated fusion and the 1-D conditional U-Net."""

from endotrain.model.policy_net import MotionPolicyNet, count_parameters

__all__ = ["MotionPolicyNet", "count_parameters"]
