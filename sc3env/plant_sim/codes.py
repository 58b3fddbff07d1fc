"""The codes of the simulated loops: quantizer + entropy coder + rate control, per cycle.

An encoder maps ``(y, lam, budget)`` (components, their model variances, the cycle's bits) to
``(decoded y, model posterior variance, bits used)``; :func:`resolve_code` names the code a
loop runs (``code=``). The curves and allocations they use are in
:mod:`sc3env.plant_sim.quantizers`.

All quantizers use the Gaussian model ``y_j ~ N(0, lam_j)`` for their decisions and their
entropy coder; the model is only approximate for the true (non-Gaussian) error, which costs
rate or distortion but never decodability, and never the bit budget.

``"ecsq"``: entropy-coded *uniform scalar quantizer*, mid-tread (index ``k = round(y/Delta)``),
    reconstruction at the model centroid of the cell: close to the rate-distortion function
    at low rate, 0.254 bits/dimension (1.53 dB) above it at high rate.
``"ecdq"``: entropy-coded *subtractively dithered* uniform quantizer (Zamir & Feder 1992):
    ``k = round((y + u) / Delta)``, ``yh = k Delta - u`` with shared dither
    ``u ~ U(-Delta/2, Delta/2)``; its error is exactly uniform and independent of the state,
    so the model covariance is exact (``Delta^2 / 12``). Poorer than ECSQ at low rate.
``"fixed"``: fixed-rate midrise uniform quantizer with ``2^b_j`` cells, ``b_j in {0, 2, 3, ..}``
    bits per component (greedy integer water-filling), step optimal for a Gaussian (Max
    1960), centroid reconstruction, and *zooming*: an index in an overload cell keeps the
    component's model variance (``ZOOM``), so the range catches up with outliers. Uses
    ``sum_j b_j <= floor(D_i)`` bits: no header, no entropy code.
``"auto"`` (default): ``"ecsq"`` for ``n >= AUTO_ENTROPY_MIN_DIM`` (32), ``"fixed"`` below. With a
    hard per-cycle budget an entropy code pays off only when many components average out its
    length; on small plants the fixed-rate code is better and more robust.

For the entropy codes, ``min_rate="auto"`` (see :func:`auto_min_rate`) makes small budgets
code fewer components at a higher rate, in turn: that is what brings the measured stability
threshold of the paper's plant within 0.07 bits per dimension of ``log2|det A|``.

Bits counted for the entropy codes (precisely)
----------------------------------------------
The base layer is one arithmetic (Shannon-Fano-Elias) codeword for (mode, scale, indices): the
mode and a global step scale ``2^(q / steps)`` are coded with ``P(q = 0) = (1 - eps)(1 - eps_q)``,
``P(q) = (1 - eps) eps_q 2^-q`` for ``q >= 1`` (``eps_q = 1/4``) and ``P(fixed) = eps``; then the
indices of the allocated components under the model pmf ``p_j(k_j)`` (for ECDQ conditioned on
the shared dither). Its length is

    L = ceil(-log2 P(mode, q) - sum_j log2 p_j(k_j)) + 1   bits,

the Shannon-Fano-Elias length of a prefix-free code (finite-precision arithmetic coding adds
at most about one more bit, not counted). The allocation aims at an expected
``L ~ floor(D_i) - 1.9 - margin_sd * sd(L)`` (``margin_sd`` 1, or 2 for ``n < 32``).
**Overflow (rate control):** if the nominal ``L`` exceeds ``D_i``, every step is coarsened by
the scale ``2^(q / steps)`` with the smallest ``q >= 1`` that fits (predicted from the
overshoot, then checked; ``steps`` per octave is a function of the model, about ``sd(L) / 2``
bits a step at high rate); if none does within eight tries, the ``fixed`` mode sends the
fixed-rate zooming code in the bits left after the mode symbol (``ceil(-log2 eps) + 1``);
with too few for that, nothing is sent (an empty
packet: 0 bits, told apart by its absence). **Refinement layer:** the whole bits left after
the base layer (the decoder knows ``D_i`` and, the codeword being self-delimiting, ``L``)
refine the sent components round-robin in priority order (largest ``lam_j`` first), each bit
halving a component's cell; concentrated refinement bits are worth less MSE than spread rate
but as much log-variance, which is what stability needs. So the bits used are ``<= D_i`` *every
cycle* for every code (the simulator checks it each step and raises if not), and the decoder's
model covariance always knows what was sent: encoder and decoder stay in step.
"""

from __future__ import annotations

import math

import numpy as np

from sc3env.plant_sim.quantizers import (
    cell_stats,
    entropy_curve,
    entropy_points,
    fixed_allocation,
    fixed_table,
    midrise_mse,
    stable_rank,
    waterfill,
)

__all__ = [
    "AUTO_ENTROPY_MIN_DIM",
    "AUTO_MIN_RATES",
    "CODES",
    "STEPS_PER_SD",
    "ZOOM",
    "auto_min_rate",
    "encode_entropy",
    "encode_fixed",
    "resolve_code",
]

CODES = ("auto", "ecsq", "ecdq", "fixed")
AUTO_ENTROPY_MIN_DIM = 32
"""``code="auto"`` uses ``"ecsq"`` for state dimensions ``n >= 32`` and ``"fixed"`` below: with a
hard per-cycle budget an entropy code pays off only when many components average out its
length (``evaluate.py bound`` measures both)."""


def resolve_code(code: str, n_state: int) -> str:
    """The code a loop of dimension ``n_state`` actually runs (resolves ``"auto"``)."""
    if code not in CODES:
        raise ValueError(f"code must be one of {CODES}, got {code!r}")
    if code == "auto":
        return "ecsq" if n_state >= AUTO_ENTROPY_MIN_DIM else "fixed"
    return code


_LN2 = math.log(2.0)


_MAX_REFINE = 30  # refinement bits per component and cycle
STEPS_PER_SD = 2.0  # rate control: scale steps per standard deviation of the code length
AUTO_MIN_RATES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def auto_min_rate(
    task_bits: np.ndarray, n_state: int | np.ndarray, log2_det_a: np.ndarray | float
) -> np.ndarray:
    """Default lowest rate (bits) at which an entropy code codes a component this cycle.

    ``clip(0.6 n / (D - log2|det A|), 0, 3)`` rounded to half bits (``3`` when
    ``D <= log2|det A|``). Reverse water-filling is MSE-optimal for one cycle but spreads a
    small budget thinly, where a scalar quantizer reduces the log-variance by only about 1.5
    bits per bit (2 at high rate): too little to beat the plant's growth. Coding fewer
    components at a higher rate, in turn (those not coded grow and come first next cycle),
    stabilizes closer to the intrinsic rate. The constant 0.6 is an empirical choice on the
    paper's plant (``evaluate.py bound`` reports the resulting thresholds).
    """
    margin = np.asarray(task_bits, dtype=float) - np.asarray(log2_det_a, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(margin > 0, 0.6 * np.asarray(n_state, dtype=float) / margin, np.inf)
    return np.round(2.0 * np.clip(r, 0.0, 3.0)) / 2.0


def _entropy_dist_of_step(code: str, t: np.ndarray) -> np.ndarray:
    """Normalized MSE ``d(t)`` of the entropy code's quantizer at any step (log-log interp)."""
    tt, _, dd, _ = entropy_points(code)
    order = np.argsort(tt)
    return np.exp(np.interp(np.log(t), np.log(tt[order]), np.log(dd[order])))


def encode_entropy(
    y: np.ndarray,
    lam: np.ndarray,
    budget: np.ndarray,
    dither_unit: np.ndarray | None,
    *,
    dither: bool,
    margin_sd: float,
    escape_prob: float,
    min_rate: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entropy-coded (dithered or not) uniform quantizer + refinement bits; see module doc."""
    code = "ecdq" if dither else "ecsq"
    n_rows = y.shape[0]
    eps = escape_prob
    # Expected overhead: ceil() (1/2 bit on average), the SFE bit and the nominal mode symbol;
    # lengths are whole bits, so the budget is floor(D).
    target = np.floor(budget) - 1.5 + math.log2(1.0 - eps) + math.log2(0.75)
    t = np.ones(y.shape)
    coded = np.zeros(y.shape, dtype=bool)
    len_sd = np.zeros(n_rows)  # model standard deviation of the codeword length
    for level in np.unique(min_rate):  # a handful of hulls at most; rows grouped by hull
        rows = min_rate == level
        curve = entropy_curve(code, float(level))
        lam_r, target_r = lam[rows], target[rows]
        idx = waterfill(lam_r, target_r, curve)
        if margin_sd > 0:
            sd = np.sqrt(curve.var[idx].sum(axis=1))
            idx = waterfill(lam_r, target_r - margin_sd * sd, curve)
        coded[rows] = idx > 0
        t[rows] = np.where(idx > 0, curve.t[idx], 1.0)
        len_sd[rows] = np.sqrt(curve.var[idx].sum(axis=1))
    sigma = np.sqrt(lam)
    # Shared dither in units of a cell, U(-1/2, 1/2) (encoder and decoder draw it alike).
    dither_unit = dither_unit - 0.5 if dither and dither_unit is not None else np.zeros(y.shape)
    n_c = coded.sum(axis=1)
    rank = stable_rank(np.where(coded, -lam, np.inf))  # priority: largest variance first
    order = np.argsort(rank, axis=1)

    def layer(scale: float | np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell lower edges (normalized) and cumulative code lengths (priority order)."""
        tt, yy = np.reshape(scale, (-1, 1)) * t[rows], y[rows] / sigma[rows]
        u = dither_unit[rows] * tt  # dither (shared randomness), uniform over one cell
        with np.errstate(invalid="ignore"):
            lo = (np.round(yy / tt + dither_unit[rows]) - 0.5) * tt - u
            lm, _ = cell_stats(lo, lo + tt)
        length = np.where(coded[rows], -lm / _LN2, 0.0)
        return lo, np.cumsum(np.take_along_axis(length, order[rows], axis=1), axis=1)

    def total_at(cum: np.ndarray, k: np.ndarray) -> np.ndarray:
        return np.take_along_axis(cum, np.maximum(k - 1, 0)[:, None], axis=1)[:, 0]

    # Rate control: if the nominal codeword does not fit, one global step scale 2^(q / steps),
    # q >= 1 sent in the codeword, coarsens every component; q is predicted from the overshoot
    # and checked (``steps`` per octave follows from the model: about sd(L) / 2 bits a step at
    # high rate). Mode code: P(q = 0) = (1 - eps)(1 - eps_q), P(q) = (1 - eps) eps_q 2^-q for
    # q >= 1, P(fixed) = eps.
    eps_q = 0.25
    cost_nominal = -math.log2(1.0 - eps) - math.log2(1.0 - eps_q)
    cost_scaled = -math.log2(1.0 - eps) - math.log2(eps_q)  # + q bits
    cost_fixed = -math.log2(eps)
    steps = np.maximum(1.0, np.round(STEPS_PER_SD * n_c / np.maximum(len_sd, 1.0)))
    active = n_c > 0
    lo = np.zeros(y.shape)
    lo[active], cum = layer(1.0, active)
    length = np.zeros(n_rows)
    length[active] = total_at(cum, n_c[active])
    bits = np.where(active, np.ceil(length + cost_nominal) + 1.0, 0.0)
    done = active & (bits <= budget)
    todo = active & ~done
    q = np.zeros(n_rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        over = (np.ceil(length + cost_scaled + 1.0) + 1.0 - budget) / np.maximum(n_c, 1)
    q[todo] = np.maximum(1.0, np.ceil(steps[todo] * over[todo]))
    scale = np.exp2(q / steps)
    for _ in range(8):
        if not np.any(todo):
            break
        lo_q, cum_q = layer(scale[todo], todo)
        length_q = total_at(cum_q, n_c[todo])
        bits_q = np.ceil(length_q + cost_scaled + q[todo]) + 1.0
        ok = bits_q <= budget[todo]
        rows = np.flatnonzero(todo)
        lo[rows[ok]] = lo_q[ok]
        bits[rows[ok]] = bits_q[ok]
        done[rows[ok]] = True
        todo[rows[ok]] = False
        # Still too long: coarsen by the predicted shortfall (at least one step).
        miss = rows[~ok]
        short = (bits_q[~ok] - budget[miss]) / n_c[miss]
        q[miss] = np.minimum(
            q[miss] + np.maximum(1.0, np.ceil(steps[miss] * short)), 8 * steps[miss]
        )
        scale[miss] = np.exp2(q[miss] / steps[miss])
    # Rows that never fit: the fixed-rate zooming code in the bits left after the mode symbol.
    fallback = active & ~done
    bits[fallback] = 0.0
    scale[fallback] = 1.0
    # A budget too small for the entropy code to code anything goes to the fixed-rate code.
    fallback |= (n_c == 0) & (budget >= math.ceil(cost_fixed) + 3.0)
    k_sent = np.where(fallback, 0, n_c)
    sent = coded & (rank < k_sent[:, None])

    # Refinement layer: the whole bits left, round-robin over the sent components in priority
    # order; rho bits split the component's cell into 2^rho equal sub-cells (the decoder
    # knows the budget and the base layer's length, hence how many bits follow).
    spare = np.floor(budget - bits)
    per = np.where(k_sent > 0, spare // np.maximum(k_sent, 1), 0.0)
    extra = spare - per * k_sent
    rho = np.where(sent, np.minimum(per[:, None] + (rank < extra[:, None]), _MAX_REFINE), 0.0)
    cell = scale[:, None] * t  # normalized cell width of the base layer
    sub = cell / np.exp2(rho)
    with np.errstate(invalid="ignore"):
        j = np.clip(np.floor((y / sigma - lo) / sub), 0.0, np.exp2(rho) - 1.0)
        lo_sub = lo + j * sub
    if dither:
        yq = sigma * (lo_sub + 0.5 * sub)
        post = lam * sub**2 / 12.0
    else:
        _, mean = cell_stats(lo_sub, lo_sub + sub)
        yq = sigma * mean
        post = lam * np.where(rho > 0, midrise_mse(sub), _entropy_dist_of_step(code, cell))
    bits = bits + rho.sum(axis=1)
    yq, post = np.where(sent, yq, 0.0), np.where(sent, post, lam)
    if np.any(fallback):
        head = math.ceil(cost_fixed) + 1.0  # mode symbol + the Shannon-Fano-Elias bit
        yq_f, post_f, bits_f = encode_fixed(
            y[fallback], lam[fallback], np.maximum(budget[fallback] - head, 0.0)
        )
        yq[fallback], post[fallback] = yq_f, post_f
        bits[fallback] = np.where(bits_f > 0, bits_f + head, 0.0)
    return yq, post, bits


ZOOM = 1.0
"""Fixed-rate code: a component whose index falls in an outer (overload) cell keeps model
variance ``ZOOM * lam`` (no contraction: the quantizer zooms out relative to a granular hit),
so that its range catches up with an outlier (zooming quantizers: Brockett & Liberzon 2000;
Nair & Evans 2004). Without it, a Gaussian tail model of the overload cell lets outliers
diverge."""


def encode_fixed(
    y: np.ndarray, lam: np.ndarray, budget: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-rate ``2^b``-cell midrise quantizer with zooming; ``sum b_j <= floor(budget)``."""
    steps, _ = fixed_table()
    b = fixed_allocation(lam, np.floor(budget))
    sigma = np.sqrt(lam)
    coded = b > 0
    half = np.exp2(np.maximum(b, 1) - 1.0)
    t = np.where(coded, steps[np.maximum(b, 1)], 1.0)
    cell = np.clip(np.floor(y / sigma / t) + half, 0.0, 2.0 * half - 1.0)
    outer = (cell == 0) | (cell == 2.0 * half - 1.0)
    lo = np.where(cell > 0, (cell - half) * t, -np.inf)
    hi = np.where(cell < 2.0 * half - 1.0, (cell + 1.0 - half) * t, np.inf)
    _, mean = cell_stats(lo, hi)
    yq = np.where(coded, sigma * mean, 0.0)
    post = np.where(coded, np.where(outer, ZOOM * lam, lam * t**2 / 12.0), lam)
    return yq, post, b.sum(axis=1).astype(float)
