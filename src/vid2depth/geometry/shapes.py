"""One shared shape check, used at the entry of every geometry function."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_shape(
    tensor: torch.Tensor, shape: Sequence[int | str], name: str, dims: dict[str, int] | None = None
) -> dict[str, int]:
    """Check `tensor` against a shape pattern and return the sizes bound to named axes.

    A pattern item is an int (that exact size), a name such as ``"B"`` (any size, but the same
    size everywhere the name appears, also across calls that share ``dims``) or ``"*"`` (any).

    Example: ``check_shape(depth, ("B", 1, "H", "W"), "depth")`` -> ``{"B": 4, "H": 128, "W": 416}``.

    Raises:
        ValueError: naming the tensor, the expected pattern and the actual shape.
    """
    dims = {} if dims is None else dims
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    pattern = "(" + ", ".join(str(s) for s in shape) + ")"
    if tensor.dim() != len(shape):
        raise ValueError(f"{name} must have shape {pattern}, got {tuple(tensor.shape)}")
    for axis, (want, got) in enumerate(zip(shape, tensor.shape)):
        if want == "*":
            continue
        if isinstance(want, int):
            if got != want:
                raise ValueError(
                    f"{name} must have shape {pattern}, got {tuple(tensor.shape)} (axis {axis})"
                )
        elif want in dims and dims[want] != got:
            raise ValueError(
                f"{name} must have shape {pattern} with {want}={dims[want]}, "
                f"got {tuple(tensor.shape)}"
            )
        else:
            dims[want] = got
    return dims
