"""``DiffusionActor``: conditioning vector -> action chunk by DDIM sampling of a ``ConditionalUnet1D``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from dp4rl.checks import check_horizon, check_tensor
from dp4rl.keys import ACTION, ACTION_CHUNK, CONDITION
from dp4rl.modules.diffusion.normalizer import Normalizer
from dp4rl.modules.diffusion.scheduler import NoiseScheduler
from dp4rl.modules.diffusion.unet import ConditionalUnet1D

__all__ = ["DiffusionActor"]


class DiffusionActor(TensorDictModuleBase):
    """Samples an action chunk from the conditioning vector, and picks the actions to execute.

    The horizon terms of Diffusion Policy: the chunk covers ``horizon`` (H) steps starting at the first
    of the ``n_obs_steps`` (To) observed frames, so its step ``To - 1`` is the action at the current
    frame; the executed actions are ``chunk[..., To - 1 : To - 1 + n_action_steps]`` (Ta), which requires
    ``To - 1 + Ta <= H``. The paper's values are H=4, To=2, Ta=3.

    Sampling starts from Gaussian noise drawn with ``generator`` (when set; else torch's global RNG)
    and runs ``num_inference_steps`` DDIM steps of ``scheduler``; the result is mapped from ``[-1, 1]``
    back to action units by ``action_normalizer``. The same generator state gives the same chunk.

    Args:
        unet (ConditionalUnet1D): the denoiser; fixes ``A`` (``unet.action_dim``) and ``C``
            (``unet.cond_dim``).

    Keyword Args:
        scheduler (NoiseScheduler, optional): the diffusion process. Defaults to ``NoiseScheduler()``
            (100 steps, ``prediction_type="sample"``, clipping to ``[-1, 1]``).
        action_normalizer (Normalizer, optional): the action ranges, fitted on the dataset.
            Defaults to an unfitted ``Normalizer(A)`` (identity), to be fitted or loaded.
        horizon (int, optional): H. Defaults to ``4``.
        n_obs_steps (int, optional): To. Defaults to ``2``.
        n_action_steps (int, optional): Ta. Defaults to ``3``.
        num_inference_steps (int, optional): DDIM steps per chunk. Defaults to ``10``.
        generator (torch.Generator, optional): the noise source for :meth:`forward`; may be set later
            through the ``generator`` attribute.
        in_keys (sequence of NestedKey, optional): ``[condition]``. Defaults to ``[CONDITION]``.
        out_keys (sequence of NestedKey, optional): ``[chunk, executed]``. Defaults to
            ``[ACTION_CHUNK, ACTION]``.

    Reads ``condition [..., C]``; writes ``action_chunk [..., H, A]`` and ``action [..., Ta, A]`` (the
    steps to execute, which :func:`make_env_policy` hands to the env one at a time).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> unet = ConditionalUnet1D(action_dim=7, cond_dim=32, down_dims=(16, 32, 64))
        >>> actor = DiffusionActor(unet, generator=torch.Generator().manual_seed(0))
        >>> td = actor(TensorDict(condition=torch.randn(5, 32), batch_size=[5]))
        >>> td["action_chunk"].shape, td["action"].shape
        (torch.Size([5, 4, 7]), torch.Size([5, 3, 7]))
        >>> torch.equal(td["action"], td["action_chunk"][:, 1:4])
        True
    """

    def __init__(
        self,
        unet: ConditionalUnet1D,
        *,
        scheduler: NoiseScheduler | None = None,
        action_normalizer: Normalizer | None = None,
        horizon: int = 4,
        n_obs_steps: int = 2,
        n_action_steps: int = 3,
        num_inference_steps: int = 10,
        generator: torch.Generator | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__()
        check_horizon(horizon, n_obs_steps, n_action_steps, where="DiffusionActor")
        unet.check_horizon(horizon, name="horizon")
        self.unet = unet
        self.scheduler = NoiseScheduler() if scheduler is None else scheduler
        self.scheduler.inference_timesteps(num_inference_steps)  # validates the step count
        self.action_normalizer = (
            Normalizer(unet.action_dim) if action_normalizer is None else action_normalizer
        )
        if self.action_normalizer.dim != unet.action_dim:
            raise ValueError(
                f"action_normalizer has dim {self.action_normalizer.dim}, the unet's action_dim is {unet.action_dim}"
            )
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.n_action_steps = n_action_steps
        self.num_inference_steps = num_inference_steps
        self.generator = generator
        self.in_keys = list(in_keys) if in_keys is not None else [CONDITION]
        self.out_keys = list(out_keys) if out_keys is not None else [ACTION_CHUNK, ACTION]
        if len(self.in_keys) != 1 or len(self.out_keys) != 2:
            raise ValueError(f"expected 1 in_key and 2 out_keys, got {self.in_keys} and {self.out_keys}")

    @property
    def executed_steps(self) -> slice:
        """The chunk steps that are executed: ``slice(To - 1, To - 1 + Ta)``."""
        return slice(self.n_obs_steps - 1, self.n_obs_steps - 1 + self.n_action_steps)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM-samples a chunk ``[..., H, A]`` in action units from ``cond [..., C]``."""
        check_tensor(str(self.in_keys[0]), cond, (self.unet.cond_dim,), floating=True)
        timesteps = self.scheduler.inference_timesteps(self.num_inference_steps).tolist()
        denoise = self.unet.conditioned_on(cond, timesteps)
        x = torch.randn(
            (*cond.shape[:-1], self.horizon, self.unet.action_dim),
            generator=generator,
            device=cond.device,
            dtype=cond.dtype,
        )
        for t in timesteps:
            x = self.scheduler.step(denoise(x, t), t, x, num_inference_steps=self.num_inference_steps)
        return self.action_normalizer.denormalize(x)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = self.sample(tensordict.get(self.in_keys[0]), generator=self.generator)
        tensordict.set(self.out_keys[0], chunk)
        tensordict.set(self.out_keys[1], chunk[..., self.executed_steps, :])
        return tensordict
