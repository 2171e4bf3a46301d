"""The paper's CNN (section II.E, Fig. 4), in PyTorch."""

from __future__ import annotations

import torch
from torch import nn

from efrs_service.perception.classes import NUM_CLASSES

FILTERS = (16, 32, 64)


class EfrsCnn(nn.Module):
    """1 x S x S binary image -> 5 class probabilities.

    Three 3x3 "same" convolutions (16, 32, 64 filters), each with batch norm and ReLU; 2x2
    max pooling (stride 2) after the first two; one fully connected layer; softmax. `forward`
    returns logits for training; `probabilities` adds the softmax and is what gets exported.
    """

    def __init__(self, image_size: int = 100) -> None:
        super().__init__()
        if image_size % 4:
            raise ValueError(f"image size must be a multiple of 4 (two 2x2 poolings), got {image_size}")
        self.image_size = image_size
        layers: list[nn.Module] = []
        channels = 1
        for i, filters in enumerate(FILTERS):
            layers += [nn.Conv2d(channels, filters, 3, padding=1), nn.BatchNorm2d(filters), nn.ReLU()]
            if i < 2:
                layers.append(nn.MaxPool2d(2, 2))
            channels = filters
        self.features = nn.Sequential(*layers)
        side = image_size // 4
        self.fc = nn.Linear(FILTERS[-1] * side * side, NUM_CLASSES)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The paper's initialisation: weights N(0, 0.01), biases 0 (batch norm: scale 1, shift 0).
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.Linear):
                nn.init.normal_(module.weight, 0.0, 0.01)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.features(x), 1))


class WithSoftmax(nn.Module):
    """The exported graph: logits -> probabilities."""

    def __init__(self, model: EfrsCnn) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.model(x), dim=1)
