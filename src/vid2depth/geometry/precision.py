"""Float32 islands: code that must not run in half precision, whatever the caller's autocast.

Projection, pose algebra, warping, ICP and the loss reductions lose pixels and percent of the
loss in float16/bfloat16 (issue #19, at 128x416 under CPU autocast: projected pixels off by
0.25 px in float16 and 5 px in bfloat16, the total loss by 4.5%), and autocast would run their
matrix products in half precision. `float32_island` turns autocast off for the arguments' devices and
raises half-precision floating arguments to float32; float32 and float64 arguments pass unchanged,
so float64 gradchecks still run in float64.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def _tensors(value: Any) -> list[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value]
    if isinstance(value, (list, tuple)):
        return [t for item in value for t in _tensors(item)]
    return []


def _at_least_float32(value: Any) -> Any:
    """`value` with every float16/bfloat16 tensor in it (also inside lists and tuples) as float32."""
    if isinstance(value, torch.Tensor):
        return value.float() if value.is_floating_point() and value.element_size() < 4 else value
    if isinstance(value, (list, tuple)):
        return type(value)(_at_least_float32(item) for item in value)
    return value


def float32_island(function: F) -> F:
    """Decorate `function` so that it runs with autocast off and its half inputs in float32.

    Its outputs are then float32 (or float64) too; gradients flow back to half inputs through
    the casts.
    """

    @functools.wraps(function)
    def island(*args: Any, **kwargs: Any) -> Any:
        device_types = {t.device.type for t in _tensors((args, tuple(kwargs.values())))}
        with ExitStack() as stack:
            for device_type in device_types:
                # The meta device (shape-only runs) has no autocast.
                if torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type):
                    stack.enter_context(torch.autocast(device_type, enabled=False))
            return function(
                *_at_least_float32(args), **{name: _at_least_float32(value) for name, value in kwargs.items()}
            )

    return island  # type: ignore[return-value]
