"""The training loss of the motion policy, on the model as LeRobot's and Diffusion Policy's policies carry it."""

from __future__ import annotations

import torch
from torch import nn

from endotrain.data import Normaliser, images_to_tensor
from endotrain.diffusion import DDIM
from endotrain.model.policy_net import MotionPolicyNet


class PolicyObjective(nn.Module):
    """x0-prediction loss of ``net`` on a training batch (``WindowDataset`` items with noise), one module so that
    DDP wraps the whole forward pass.

    ``||f(x_t, t, I_t, I_{t+k}, s~) - x0||^2`` with ``x_t`` from the forward process (endotrain.diffusion), plus, with
    the auxiliary head, ``||aux(cond) - x0||^2``.
    """

    def __init__(self, net: MotionPolicyNet, normaliser: Normaliser, ddim: DDIM, amp: bool = False) -> None:
        super().__init__()
        self.net = net
        self.normaliser = normaliser
        self.ddim = ddim
        self.amp = amp

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The scalar loss of one batch already on the device."""
        x0 = self.normaliser.normalise("action", batch["action"])
        x_t = self.ddim.add_noise(x0, batch["eps"], batch["t"])
        state = self.normaliser.normalise("state", batch["state"])
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.amp):
            pred, aux = self.net(x_t, batch["t"], images_to_tensor(batch["img_t"]),
                                 images_to_tensor(batch["img_tk"]), state, with_aux=True, flow=batch.get("flow"))
        loss = torch.nn.functional.mse_loss(pred.float(), x0)
        if aux is not None:
            # The diffusion loss reaches the encoder only at high noise levels (at low ones x_t already holds
            # x0); a direct regression of x0 from the condition trains the encoder at every step.
            loss = loss + torch.nn.functional.mse_loss(aux.float(), x0)
        return loss

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.compute_loss(batch)
