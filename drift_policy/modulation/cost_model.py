"""A cost model that picks, per layer, rank and input shape, the cheapest way to train a
rank-modulated layer (see :mod:`drift_policy.modulation.paths`).

The model counts multiply-adds per kernel and divides by a per-kernel-class rate, plus a fixed
cost per kernel call and a cost per element for the additions the factorised paths need::

    seconds = sum_kernels (macs / rate[class] + call_overhead) + elements * element_cost

Rates differ by class because a CPU library runs them at very different speeds: oneDNN's
convolution weight gradient is slow on short sequences (measured on the 2-core Xeon of these
machines, one thread: 14 GMAC/s at length 4, 40 at length 8, 64 at length 16, against about
60 for the forward), so its rate is scaled by ``min(1, length / weight_grad_saturation)``.
The constants are fits to micro-benchmarks on that machine (``benchmarks/rank_step.py
--check-cost-model`` prints measured against predicted); only the ratios between them matter
for the choice. The CUDA constants are placeholders that were never measured (no GPU was
available); they keep the choice sensible (weight gradients at full speed) but are not fits.
"""

from __future__ import annotations

import dataclasses

from drift_policy.modulation.spec import LayerSpec

PathName = str


@dataclasses.dataclass(frozen=True)
class CostModel:
    """Rates in multiply-adds per second; overheads in seconds."""

    conv_forward_rate: float
    conv_input_grad_rate: float
    conv_weight_grad_rate: float
    gemm_rate: float
    call_overhead: float
    element_cost: float
    # Length at which the convolution weight gradient reaches its full rate (CPU oneDNN).
    weight_grad_saturation: float = 1.0

    def _weight_grad_rate(self, length: float) -> float:
        scale = min(1.0, max(length, 1.0) / self.weight_grad_saturation)
        return self.conv_weight_grad_rate * scale

    def estimate(
        self,
        spec: LayerSpec,
        rank: int,
        positions: int,
        path: PathName,
        needs_input_grad: bool = True,
        length: int | None = None,
    ) -> float:
        """Predicted seconds for one forward and backward of the layer on ``positions``
        positions (batch times length) with the trainable rank ``rank``.

        ``path`` is ``"dense"`` (an ordinary trainable weight), ``"frozen"`` (an ordinary weight
        with no weight gradient: the floor), or one of ``reference``, ``split``, ``merged``.
        """
        m, n = spec.matrix_shape
        r = rank
        p = float(positions)
        seq = float(length if length is not None else positions)
        linear = spec.kind == "linear"
        fwd = self.gemm_rate if linear else self.conv_forward_rate
        dxr = self.gemm_rate if linear else self.conv_input_grad_rate
        dwr = self.gemm_rate if linear else self._weight_grad_rate(seq)
        # Terms as (macs, rate); each is one kernel call.
        terms: list[tuple[float, float]] = []
        elements = 0.0
        dense_fwd = (m * n * p, fwd)
        dense_dx = (m * n * p, dxr)
        dense_dw = (m * n * p, dwr)
        # The factorised trainable part: the n-side (k-tap) and the m-side (1x1) operations.
        side_n, side_m = n * r * p, m * r * p
        fact_fwd = [(side_n, fwd), (side_m, fwd)]
        fact_dw = [(side_n, dwr), (side_m, dwr)]
        fact_dz = [(side_m, dxr)]
        fact_dx = [(side_n, dxr)]
        recompose = [(m * n * r, self.gemm_rate)]
        out_elems = m * p
        if path == "dense":
            terms = [dense_fwd, dense_dw] + ([dense_dx] if needs_input_grad else [])
        elif path == "frozen":
            terms = [dense_fwd] + ([dense_dx] if needs_input_grad else [])
            elements += 2 * out_elems  # the bias added outside, and its gradient
        elif path == "reference":
            terms = [*recompose, dense_fwd, dense_dw, (2 * m * n * r, self.gemm_rate)]
            terms += [dense_dx] if needs_input_grad else []
            elements += 2 * m * n
        elif path == "split":
            terms = [dense_fwd, *fact_fwd, *fact_dz, *fact_dw]
            terms += [dense_dx, *fact_dx] if needs_input_grad else []
            elements += 3 * out_elems + (n * p if needs_input_grad else 0)
        elif path == "merged":
            terms = [*recompose, dense_fwd, *fact_fwd, *fact_dz, *fact_dw]
            terms += [dense_dx] if needs_input_grad else []
            elements += 4 * out_elems + m * n
        else:
            raise ValueError(f"cost model: unknown path {path!r}")
        seconds = sum(macs / rate + self.call_overhead for macs, rate in terms)
        return seconds + elements * self.element_cost

    def choose(
        self,
        spec: LayerSpec,
        rank: int,
        positions: int,
        needs_input_grad: bool = True,
        length: int | None = None,
    ) -> PathName:
        """The cheapest training path for a layer below its full rank."""
        candidates = ["reference"]
        if spec.factorisable:
            candidates += ["split", "merged"]
        return min(
            candidates,
            key=lambda p: self.estimate(spec, rank, positions, p, needs_input_grad, length),
        )


#: Fitted on the 2-core Xeon (Sapphire Rapids, AVX-512) of these machines, one thread.
CPU_COST_MODEL = CostModel(
    conv_forward_rate=55e9,
    conv_input_grad_rate=55e9,
    conv_weight_grad_rate=60e9,
    gemm_rate=70e9,
    call_overhead=30e-6,
    element_cost=1.0e-9,
    weight_grad_saturation=16.0,
)

#: Never measured (no GPU was available to this project's sessions): plausible placeholders.
CUDA_COST_MODEL = CostModel(
    conv_forward_rate=40e12,
    conv_input_grad_rate=40e12,
    conv_weight_grad_rate=40e12,
    gemm_rate=50e12,
    call_overhead=8e-6,
    element_cost=1.0e-12,
)


def default_cost_model(device_type: str) -> CostModel:
    """The cost model used for layers on ``device_type`` ("cpu", "cuda", ...)."""
    return CUDA_COST_MODEL if device_type == "cuda" else CPU_COST_MODEL
