"""A cost model that picks, per layer, rank and input shape, the cheapest way to train a
rank-modulated layer (see :mod:`drift_policy.modulation.paths`).

The model counts multiply-adds per kernel and divides by a per-kernel-class rate, plus a fixed
cost per kernel call and a cost per element for the additions the factorised paths need::

    seconds = sum_kernels (macs / rate[class] + call_overhead) + elements * element_cost
              + gathered_elements * gather_cost + trainable_numbers * optimizer_element_cost

Rates differ by class because a CPU library runs them at very different speeds. Measured on
the 2-core Xeon of these machines, one thread, counting only the multiply-adds on real input
(oneDNN skips the taps on zero padding): convolution forward and input gradient 31-45 GMAC/s
at length 4, about 60 at length 8 and 16; weight gradient 14-16 at length 4, 32-35 at length
8, 57 at length 16; matrix products 71-79 at every size used here; Adam 4 ns per parameter.
So convolution rates are scaled by ``min(1, length / saturation)``. The constants below are
those fits; ``benchmarks/rank_step.py --check-cost-model`` times every path of every layer
shape of a U-Net against the predictions (on the cpu preset it picked the fastest path in 31 of
42 layer-rank cases, its other picks costing 5 ms of a 2 s step). Only the ratios between
constants matter for the choice. The CUDA constants are placeholders that were never measured
(no GPU was available); they keep the choice sensible (weight gradients at full speed) but are
not fits.
"""

from __future__ import annotations

import dataclasses

from drift_policy.modulation.spec import LayerSpec

PathName = str


@dataclasses.dataclass(frozen=True)
class CostModel:
    """Rates in multiply-adds per second; overheads and per-element costs in seconds."""

    conv_forward_rate: float
    conv_input_grad_rate: float
    conv_weight_grad_rate: float
    gemm_rate: float
    call_overhead: float
    element_cost: float
    # Seconds per element copied with a strided gather (im2col, transposes).
    gather_cost: float = 0.0
    # Seconds per trainable number for the optimizer step and the gradient buffer.
    optimizer_element_cost: float = 0.0
    # Sequence lengths at which the convolution forward / input gradient and the weight
    # gradient reach their full rates (CPU oneDNN); shorter sequences scale the rate down.
    conv_saturation: float = 1.0
    weight_grad_saturation: float = 1.0

    def _rates(self, kind: str, length: float) -> tuple[float, float, float]:
        if kind == "linear":
            return self.gemm_rate, self.gemm_rate, self.gemm_rate
        length = max(length, 1.0)
        short = min(1.0, length / self.conv_saturation)
        short_w = min(1.0, length / self.weight_grad_saturation)
        return (
            self.conv_forward_rate * short,
            self.conv_input_grad_rate * short,
            self.conv_weight_grad_rate * short_w,
        )

    def estimate(
        self,
        spec: LayerSpec,
        rank: int,
        input_shape: tuple[int, ...],
        path: PathName,
        needs_input_grad: bool = True,
    ) -> float:
        """Predicted seconds for one forward, backward and optimizer update of the layer on an
        input of ``input_shape`` with the trainable rank ``rank``.

        ``path`` is ``"dense"`` (an ordinary trainable weight), ``"frozen"`` (an ordinary weight
        with no weight gradient: the floor), or one of ``reference``, ``split``,
        ``split_gemm``, ``merged``.
        """
        m, n = spec.matrix_shape
        geo = spec.geometry(tuple(input_shape))
        r, p = float(rank), float(geo.positions)
        fwd, dxr, dwr = self._rates(spec.kind, float(geo.length))
        gemm = self.gemm_rate
        dx = needs_input_grad
        # Convolution libraries skip the taps on zero padding; matrix products on unfolded
        # input (and the recomposition) do not.
        dense = m * n * p * geo.valid_fraction
        side_n, side_m = n * r * p, m * r * p  # the k-tap (n) and 1x1 (m) halves of U S Vh
        conv_n = side_n * geo.valid_fraction
        # (multiply-adds, rate) per kernel call, and element-wise traffic, per path.
        terms: list[tuple[float, float]]
        elements = gathers = 0.0
        if path == "dense":
            terms = [(dense, fwd), (dense, dwr)] + ([(dense, dxr)] if dx else [])
            trainable = m * n
        elif path == "frozen":
            terms = [(dense, fwd)] + ([(dense, dxr)] if dx else [])
            elements = 2 * m * p  # the bias added outside, and its gradient
            trainable = 0
        else:
            trainable = r * (m + n + 1)
            if path == "reference":
                terms = [(m * n * r, gemm), (dense, fwd), (dense, dwr), (2 * m * n * r, gemm)]
                terms += [(dense, dxr)] if dx else []
                elements = 2 * m * n
            elif path == "split":
                terms = [(dense, fwd), (conv_n, fwd), (side_m, fwd), (side_m, dxr)]
                terms += [(conv_n, dwr), (side_m, dwr)]
                terms += [(dense, dxr), (conv_n, dxr)] if dx else []
                elements = 3 * m * p + (n * p / spec.kernel_size if dx else 0)
            elif path == "split_gemm":
                terms = [(dense, fwd), (side_n, gemm), (side_m, gemm), (side_m, gemm)]
                terms += [(side_m, gemm), (side_n, gemm)]
                terms += [(dense, dxr), (conv_n, dxr)] if dx else []
                elements = 3 * m * p + (n * p / spec.kernel_size if dx else 0)
                gathers = 2 * n * p + 2 * m * p  # im2col twice, two transposes
            elif path == "merged":
                terms = [(m * n * r, gemm), (dense, fwd), (conv_n, fwd), (side_m, fwd)]
                terms += [(side_m, dxr), (conv_n, dwr), (side_m, dwr)]
                terms += [(dense, dxr)] if dx else []
                elements = 4 * m * p + m * n
            else:
                raise ValueError(f"cost model: unknown path {path!r}")
        seconds = sum(macs / rate + self.call_overhead for macs, rate in terms)
        seconds += elements * self.element_cost + gathers * self.gather_cost
        return seconds + trainable * self.optimizer_element_cost

    def choose(
        self,
        spec: LayerSpec,
        rank: int,
        input_shape: tuple[int, ...],
        needs_input_grad: bool = True,
    ) -> PathName:
        """The cheapest training path for a layer below its full rank."""
        candidates = ["reference"]
        if spec.factorisable:
            candidates += ["split", "merged"]
            if spec.kind == "conv1d":
                candidates.append("split_gemm")
        return min(
            candidates,
            key=lambda p: self.estimate(spec, rank, input_shape, p, needs_input_grad),
        )


#: Fitted on the 2-core Xeon (Sapphire Rapids, AVX-512) of these machines, one thread.
CPU_COST_MODEL = CostModel(
    conv_forward_rate=62e9,
    conv_input_grad_rate=62e9,
    conv_weight_grad_rate=60e9,
    gemm_rate=75e9,
    call_overhead=15e-6,
    element_cost=0.6e-9,
    gather_cost=1.5e-9,
    optimizer_element_cost=4.5e-9,
    conv_saturation=7.0,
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
    gather_cost=2.0e-12,
    optimizer_element_cost=2.0e-11,
)


def default_cost_model(device_type: str) -> CostModel:
    """The cost model used for layers on ``device_type`` ("cpu", "cuda", ...)."""
    return CUDA_COST_MODEL if device_type == "cuda" else CPU_COST_MODEL
