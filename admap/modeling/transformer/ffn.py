"""mmcv's two-layer feed-forward block, shared by the ADMap and MapTRv2 decoder layers."""
from __future__ import annotations

from torch import Tensor, nn

__all__ = ["FFN", "default_rate"]


class FFN(nn.Module):
    """mmcv FFN with two fcs: x + drop(fc2(drop(relu(fc1(x)))))."""

    def __init__(self, embed_dims: int, feedforward_channels: int, ffn_drop: float = 0.0):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(embed_dims, feedforward_channels), nn.ReLU(inplace=True),
                          nn.Dropout(ffn_drop)),
            nn.Linear(feedforward_channels, embed_dims),
            nn.Dropout(ffn_drop))

    def forward(self, x: Tensor, identity: Tensor | None = None) -> Tensor:
        return (x if identity is None else identity) + self.layers(x)


def default_rate(value: float | None, fallback: float) -> float:
    """A layer's own dropout rate, or the shared one when it has none."""
    return fallback if value is None else value
