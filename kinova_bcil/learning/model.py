"""The network of Fig. (NN model): stacked LSTM layers (4 x 200) and one fully connected layer (200 -> 18).

It maps normalised slave responses (theta_s, dtheta_s, tau_s) to the normalised master response 20 ms later.
"""

from __future__ import annotations

import torch
from torch import nn

from kinova_bcil.config import ModelConfig

State = tuple[torch.Tensor, torch.Tensor]


class BcilLSTM(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.lstm = nn.LSTM(
            input_size=self.cfg.input_size,
            hidden_size=self.cfg.hidden_size,
            num_layers=self.cfg.num_layers,
            batch_first=True,
        )
        self.fc = nn.Linear(self.cfg.hidden_size, self.cfg.output_size)

    def forward(self, x: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        """x (B, T, input_size) -> y (B, T, output_size), and the (h, c) state, each (layers, B, hidden)."""
        out, new_state = self.lstm(x, state)
        return self.fc(out), new_state

    def zero_state(self, batch: int = 1) -> State:
        p = next(self.parameters())
        shape = (self.cfg.num_layers, batch, self.cfg.hidden_size)
        return torch.zeros(shape, dtype=p.dtype, device=p.device), torch.zeros(shape, dtype=p.dtype, device=p.device)
