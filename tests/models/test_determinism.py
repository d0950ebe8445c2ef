"""Gradients that must not depend on thread timing: repeated backward passes agree bit for bit."""

from __future__ import annotations

import torch

from moomins.models.illumination.probes import NearField


def test_near_field_gradients_are_bitwise_repeatable() -> None:
    # 40k shaded points share 128 probes: each probe's blend logit gathers ~2.5k gradient
    # entries. Summed by atomic float adds (the backward of advanced indexing on CPU), they came
    # out different on every repeat; the fixed-order sum must give identical bits each time.
    near = NearField(num_probes=128, num_sites=256)
    near.reset_positions(torch.tensor([-1.0, -1.0, 3.0]), torch.tensor([1.0, 1.0, 5.0]),
                         torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    points = torch.rand(40000, 3, generator=g) * torch.tensor([2.0, 2.0, 2.0]) + torch.tensor([-1.0, -1.0, 3.0])
    directions = torch.nn.functional.normalize(torch.randn(40000, 3, generator=g), dim=-1)
    roughness = torch.rand(40000, 1, generator=g)
    upstream = torch.rand(40000, 2, generator=g)
    grads = []
    for _ in range(5):
        near.zero_grad(set_to_none=True)
        c_near, a_bar = near(points, directions, roughness)
        (torch.cat([c_near, a_bar], dim=1) * upstream).sum().backward()
        grads.append([p.grad.clone() for p in near.parameters() if p.grad is not None])
    assert grads[0], "no gradient reached the near field"
    for other in grads[1:]:
        for first, again in zip(grads[0], other):
            assert torch.equal(first, again)
