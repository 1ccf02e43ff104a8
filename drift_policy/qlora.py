"""QLoRA, the paper's appendix baseline: LoRA adapters on a frozen base stored in 4 bits.

    inject_qlora(unet, rank=64)   # every Conv1d: an NF4 base (4 bits a weight) plus adapters

The base weight, seen as a matrix as LoRA sees it (:mod:`drift_policy.lora`), is quantised to
NF4 (Dettmers et al.'s 4-bit normal float: blocks of 64 weights, each scaled by its absolute
maximum, the block scales quantised again to 8 bits) by torchao's ``to_nf4``, which the
``qlora`` extra installs. The layer keeps the quantised base as plain buffers, so state
dicts, checkpoints read with ``weights_only=True``, deep copies, device moves and DDP's
buffer broadcast treat them as any buffer:

- ``base_codes``: uint8, two 4-bit codes a byte (the flattened weight, zero-padded to whole
  blocks);
- ``base_scales``: int8, each block's scale, quantised; ``base_scale_factors`` and
  ``base_scale_mean``: what turns them back into the scales;
- ``base_levels``: the 16 NF4 values.

Every forward dequantises the base (it takes no gradient) and adds the adapters' update in
the weights' own dtype, as QLoRA computes in its compute dtype. :meth:`QLoRALayer.merge`
(used by :func:`drift_policy.set_lora_rank`, so by ``RankScheduler(method="lora")``)
dequantises, adds the update and quantises again: unlike LoRA's merge it changes the weight,
by the quantisation error of the merged weight. :class:`drift_policy.EMA` reads
``weight_terms()`` (the dequantised base and the adapters), so it averages the effective
weights exactly, as for LoRA.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from drift_policy.adapted.layer import Replacement
from drift_policy.lora import LoRALayer, inject_adapters
from drift_policy.optim import NOT_GIVEN, OptimizerArg

__all__ = ["NF4_BLOCK", "QLoRALayer", "inject_qlora", "nf4"]

#: Weights per NF4 block (QLoRA's 64).
NF4_BLOCK = 64
#: Block scales per group of the second quantisation (QLoRA's 256; fewer where the block
#: count is not a multiple of it: the largest divisor of the count up to 256).
SCALE_GROUP = 256
#: torchao's names of an NF4 tensor's parts -> this layer's buffers.
PARTS = {
    "quantized_data": "base_codes",
    "quantized_scalers": "base_scales",
    "quantization_factor": "base_scale_factors",
    "scaler_mean": "base_scale_mean",
    "nf4": "base_levels",
}


@contextmanager
def _quiet(*names: str) -> Iterator[None]:
    """Silence the named loggers below errors while importing: torchao logs, on a machine
    without CUDA, that its CUDA kernels do not load (its NF4 tensor needs none)."""
    loggers = [logging.getLogger(name) for name in names]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


@functools.cache
def nf4() -> tuple[Any, Any]:
    """torchao's ``NF4Tensor`` class and ``to_nf4``, or an ImportError that names the extra
    to install."""
    try:
        with _quiet("torchao", "torch.utils._pytree"):
            from torchao.quantization import NF4Tensor, to_nf4
    except ImportError as error:
        raise ImportError(
            "drift_policy.qlora needs torchao (its NF4 quantisation), which is not installed: "
            'pip install "drift-mvs[qlora]"'
        ) from error
    return NF4Tensor, to_nf4


def _scale_group(blocks: int) -> int:
    """The largest divisor of ``blocks`` up to :data:`SCALE_GROUP` (torchao needs one)."""
    return max(d for d in range(1, min(blocks, SCALE_GROUP) + 1) if blocks % d == 0)


class QLoRALayer(LoRALayer):
    """A LoRA layer whose frozen base is stored in NF4 (see the module docstring).

    Its state dict holds the base's buffers, ``up``, ``down``, ``bias``, ``rank`` and the
    effective weight as ``weight``, for plain loaders."""

    own_weight_keys = (*PARTS.values(), "up", "down")

    def __init__(
        self,
        base: nn.Module,
        rank: int,
        alpha: float = 1.0,
        train_bias: bool = True,
        name: str = "",
        generator: torch.Generator | None = None,
        block_size: int = NF4_BLOCK,
    ) -> None:
        nf4()  # the missing extra is named before anything changes
        if isinstance(block_size, bool) or not isinstance(block_size, int):
            raise ValueError(f"module {name!r}: block_size must be an int, got {block_size!r}")
        if block_size < 2 or block_size % 2:
            raise ValueError(f"module {name!r}: block_size must be even and >= 2, got {block_size}")
        super().__init__(base, rank, alpha, train_bias, name, generator)
        self.block_size = block_size
        self._context: dict[str, Any] = {}
        self._store(self._buffers.pop("base_weight"))  # type: ignore[arg-type]

    # -- the quantised base -----------------------------------------------------------------

    def _store(self, matrix: Tensor) -> None:
        """Quantise ``matrix`` (m x n) into the base's buffers (in place once they exist)."""
        flat = matrix.detach().reshape(-1)
        pad = (-flat.numel()) % self.block_size
        if pad:
            flat = torch.cat([flat, flat.new_zeros(pad)])
        blocks = flat.numel() // self.block_size
        quantized = nf4()[1](flat.contiguous(), self.block_size, _scale_group(blocks))
        names, self._context = quantized.__tensor_flatten__()
        if set(names) != set(PARTS):
            raise RuntimeError(
                f"module {self.module_name!r}: torchao's NF4 tensor holds {sorted(names)}, "
                f"this layer stores {sorted(PARTS)}: an unsupported torchao version"
            )
        for part, buffer in PARTS.items():
            value = getattr(quantized, part).detach().contiguous()
            if buffer in self._buffers:
                self._buffers[buffer].copy_(value)  # type: ignore[union-attr]
            else:
                self.register_buffer(buffer, value)

    def _dequantize(self, parts: Mapping[str, Tensor]) -> Tensor:
        """The m x n base from its buffers ``{torchao part name: tensor}``."""
        like = parts["scaler_mean"]
        context = dict(self._context)
        context["tensor_meta"] = dataclasses.replace(
            context["tensor_meta"], device=like.device, dtype=like.dtype
        )
        with torch.no_grad():
            tensor = nf4()[0].__tensor_unflatten__(dict(parts), context, None, None)
            flat = tensor.get_original_weight()
        m, n = self.matrix_shape
        return flat[: m * n].view(m, n)

    def base_matrix(self) -> Tensor:
        """The base weight, dequantised (an m x n matrix that takes no gradient)."""
        return self._dequantize({part: self._buffers[b] for part, b in PARTS.items()})  # type: ignore[misc]

    def base_bytes(self) -> int:
        """The bytes the quantised base takes (codes, scales and levels)."""
        return sum(b.numel() * b.element_size() for b in self._base_buffers())

    def _base_buffers(self) -> list[Tensor]:
        return [self._buffers[b] for b in PARTS.values()]  # type: ignore[misc]

    def _like(self) -> dict[str, torch.dtype | torch.device]:
        mean = self._buffers.get("base_scale_mean")
        if mean is None:  # LoRALayer's constructor, before the base is quantised
            return super()._like()
        return {"dtype": mean.dtype, "device": mean.device}

    def merge(self) -> None:
        """Fold the adapters into the base, quantise it again and zero ``up``: the weight
        changes by the quantisation error of the merged weight."""
        with torch.no_grad():
            merged = torch.addmm(self.base_matrix(), self.up, self.down, alpha=self.alpha)
            self._store(merged)
            self.up.zero_()

    def _recompose(self, parts: dict[str, Tensor]) -> Tensor | None:
        base = {part: parts[b] for part, b in PARTS.items()}
        if any(
            tuple(base[p].shape) != tuple(mine.shape)
            for p, mine in zip(PARTS, self._base_buffers(), strict=True)
        ):
            return None
        up, down = parts["up"], parts["down"]
        m, n = self.matrix_shape
        r = up.shape[-1] if up.dim() == 2 else -1
        if (tuple(up.shape), tuple(down.shape)) != ((m, r), (r, n)):
            return None
        return self._compose(self._dequantize(base), up, down)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, base=nf4 (blocks of {self.block_size})"


def inject_qlora(
    model: nn.Module,
    rank: int | Mapping[str, int],
    alpha: float = 1.0,
    layers: Sequence[type[nn.Module]] = (nn.Conv1d,),
    exclude: Sequence[str] = (),
    train_bias: bool = True,
    generator: torch.Generator | None = None,
    optimizer: OptimizerArg = NOT_GIVEN,
    block_size: int = NF4_BLOCK,
) -> list[Replacement]:
    """:func:`drift_policy.inject_lora` with the frozen base stored in NF4 (a
    :class:`QLoRALayer` per matching layer): the same selection, ranks and optimizer rules.
    The outputs change by the quantisation error of the base (the adapters start at zero)."""
    if not isinstance(block_size, int) or block_size < 2 or block_size % 2:
        raise ValueError(f"inject_qlora: block_size must be an even int >= 2, got {block_size!r}")
    return inject_adapters(
        model,
        rank,
        lambda layer, r, name: QLoRALayer(
            layer, r, alpha, train_bias, name, generator, block_size=block_size
        ),
        layers,
        exclude,
        optimizer,
        "inject_qlora",
    )
