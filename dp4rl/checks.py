"""Input validation shared by every layer: fail early, name the key, show expected vs received."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["check_horizon", "check_tensor"]


def check_tensor(
    name: str,
    value: torch.Tensor,
    trailing_shape: Sequence[int | None],
    *,
    dtype: torch.dtype | Sequence[torch.dtype] | None = None,
    floating: bool = False,
) -> None:
    """Raises ``ValueError``/``TypeError`` unless ``value`` ends with ``trailing_shape``.

    Args:
        name (str): the key or argument name, used in the message.
        value (torch.Tensor): the tensor to check.
        trailing_shape (sequence of int or None): the expected trailing dims; ``None`` matches any size.
            Leading (batch) dims are free.
        dtype (torch.dtype or sequence of dtypes, optional): the accepted dtype(s).
        floating (bool, optional): if ``True``, any floating dtype is accepted. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> check_tensor("depth", torch.zeros(2, 8, 8, 1), (None, None, 1), floating=True)
        >>> check_tensor("depth", torch.zeros(2, 8, 8), (None, None, 1))
        Traceback (most recent call last):
        ...
        ValueError: 'depth': expected shape [..., *, *, 1], got [2, 8, 8]
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name!r}: expected a torch.Tensor, got {type(value).__name__}")
    expected = "[..., " + ", ".join("*" if s is None else str(s) for s in trailing_shape) + "]"
    received = list(value.shape)
    tail = received[len(received) - len(trailing_shape) :] if trailing_shape else []
    if len(received) < len(trailing_shape) or any(
        s is not None and s != r for s, r in zip(trailing_shape, tail, strict=True)
    ):
        raise ValueError(f"{name!r}: expected shape {expected}, got {received}")
    if floating and not value.is_floating_point():
        raise TypeError(f"{name!r}: expected a floating dtype, got {value.dtype}")
    if dtype is not None:
        accepted = (dtype,) if isinstance(dtype, torch.dtype) else tuple(dtype)
        if value.dtype not in accepted:
            raise TypeError(
                f"{name!r}: expected dtype {' or '.join(map(str, accepted))}, got {value.dtype}"
            )


def check_horizon(horizon: int, n_obs_steps: int, n_action_steps: int, *, where: str) -> None:
    """Raises ``ValueError`` unless Diffusion Policy's horizon terms fit together.

    The ``n_obs_steps`` observed frames end at chunk step ``To - 1``, where the ``n_action_steps``
    executed actions start, so ``1 <= To <= H``, ``Ta >= 1`` and ``To - 1 + Ta <= H``.

    Examples:
        >>> check_horizon(4, 2, 3, where="actor")
        >>> check_horizon(4, 2, 4, where="actor")
        Traceback (most recent call last):
        ...
        ValueError: actor: need 1 <= n_obs_steps <= horizon, n_action_steps >= 1 and n_obs_steps - 1 + n_action_steps <= horizon; got horizon=4, n_obs_steps=2, n_action_steps=4
    """
    if not 1 <= n_obs_steps <= horizon or n_action_steps < 1 or n_obs_steps - 1 + n_action_steps > horizon:
        raise ValueError(
            f"{where}: need 1 <= n_obs_steps <= horizon, n_action_steps >= 1 and "
            f"n_obs_steps - 1 + n_action_steps <= horizon; got horizon={horizon}, "
            f"n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}"
        )
