r"""Paper 000's significance rules, as pure functions over per-trial test costs.

What the paper states (000, §4.1, Table 1 and 2 captions, §5.1, §5.2):

* **Test.** "Mann-Whitney U test (also called the Wilcoxon rank-sum test)" over the trials (3 folds
  × 5 trials = 15 per method and column). Every claim is "A outperforms B with p ≤ 0.05", i.e. A's
  costs are lower: we read it as the one-sided test (alternative: A's costs are stochastically
  smaller), α = 0.05, with ``≤`` (so p = 0.05 exactly counts). The paper names no exact/asymptotic
  choice; scipy's default (``method="auto"``: exact below 8 samples without ties, else the normal
  approximation with continuity correction) is used.
* **Table 1, bold.** An ensemble's cell (method m, column k) is bold when m at k outperforms the
  Single Policy "when comparing with Single Policy's every column": p(m_k < single_j) ≤ α for all
  columns j (the caption's "within any column" is read through that sentence of §5.1).
* **Table 1, star.** The diverse ensemble's cell at column k gets a ``*`` when it outperforms "the
  others in every column": p(diverse_k < o_j) ≤ α for every other method o (Single Policy and the
  non-diverse ensemble) and every column j.
* **Table 2, bold.** A diverse method's cell is bold when it outperforms its non-diverse version
  "within the same column": p(diverse_s,k < non_diverse_s,k) ≤ α.
* **§5.2.** Diverse σ-weighted vs diverse Simple-averaging and vs diverse Min-σ, column by column
  (the paper finds the first significant at 40, 80, 120 and the second not significant).

Inputs are per-trial costs, one row per column: ``[columns, trials]`` arrays. A NaN anywhere in a
comparison (a run that did not reach that column) makes its p-value NaN, which is never
significant.

**Beyond the paper's tables** (issue #30.4): the studies under ``research/`` compare paired runs
(the same bundle with and without a blend, the same home under two controllers). For those,
:func:`wilcoxon_signed_rank` is the exact signed-rank test without structural zero pairs, two-sided
unless a direction was declared before looking, and :func:`holm` corrects a family of such tests.
The paper's own rules above stay one-sided: their direction is the paper's, declared in advance.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

ALPHA = 0.05
"""Significance level of every claim in paper 000 (p ≤ 0.05)."""

EXACT_MAX_PAIRS = 25
"""Largest count of non-zero differences whose signed-rank distribution is enumerated exactly;
above it the normal approximation (with the tie correction) is used, as is usual."""

Alternative = Literal["two-sided", "less", "greater"]
"""The alternative of a paired test: ``less`` means x's values tend to be below y's."""


@dataclass(frozen=True)
class PairedTest:
    """One paired comparison of x against y.

    Attributes:
        p: The p-value (1.0 when every difference is zero: nothing to test).
        pairs: How many pairs differed (the zero differences are dropped).
        lowered: How many pairs had x < y.
        exact: Whether ``p`` comes from the exact distribution (``pairs`` ≤ EXACT_MAX_PAIRS).
    """

    p: float
    pairs: int
    lowered: int
    exact: bool


def wilcoxon_signed_rank(
    x: ArrayLike, y: ArrayLike, alternative: Alternative = "two-sided"
) -> PairedTest:
    """The Wilcoxon signed-rank test of paired x and y, exact for up to 25 non-zero differences.

    Zero differences are structural here (the same run twice: a blend whose chosen weight made it
    the part it is compared with), so they carry no evidence and are dropped (Wilcoxon's own
    rule) before ranking. Tied |differences| get their mid-ranks, and the exact null distribution
    is that of Σ ranks under random signs *of these mid-ranks*: counted over twice the ranks
    (integers) by convolution, so ties keep the test exact. scipy's ``wilcoxon`` instead switches
    to the normal approximation whenever a zero or a tie is present (its p = 0.0216 for five
    lowered pairs beside nine zeros, where the exact one-sided p is 1/32 = 0.031).

    Args:
        x: ``[n]`` values of the first condition.
        y: ``[n]`` values of the paired second condition.
        alternative: ``two-sided`` (default), or ``less`` / ``greater`` when that direction was
            declared before the data were seen.

    Raises:
        ValueError: Unequal lengths, non-finite values, or an unknown alternative.
    """
    from scipy.stats import norm, rankdata

    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have equal lengths, got {a.size} and {b.size}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("paired samples must be finite")
    if alternative not in ("two-sided", "less", "greater"):
        raise ValueError(f"alternative must be two-sided, less or greater, got {alternative!r}")
    d = a - b
    d = d[d != 0.0]
    n = int(d.size)
    lowered = int(np.sum(d < 0))
    if n == 0:
        return PairedTest(p=1.0, pairs=0, lowered=0, exact=True)
    doubled = np.rint(2.0 * rankdata(np.abs(d))).astype(np.int64)  # mid-ranks × 2: integers
    t_plus = int(doubled[d > 0].sum())
    total = int(doubled.sum())
    if n <= EXACT_MAX_PAIRS:
        counts = np.zeros(total + 1, dtype=np.float64)
        counts[0] = 1.0
        for r in doubled:  # each rank joins T+ or not: one shift-and-add per rank
            counts[r:] = counts[r:] + counts[: total + 1 - r].copy()
        pmf = counts / counts.sum()
        below = float(pmf[: t_plus + 1].sum())  # P(T+ ≤ t): x below y is a small T+
        above = float(pmf[t_plus:].sum())
        exact = True
    else:
        _, tie_counts = np.unique(np.abs(d), return_counts=True)
        mean = total / 2.0  # in doubled units: E[2·T+] = Σ 2r / 2
        variance = (
            n * (n + 1) * (2 * n + 1) / 24.0 - np.sum(tie_counts**3 - tie_counts) / 48.0
        ) * 4
        z = (t_plus - mean) / np.sqrt(variance)
        below, above = float(norm.cdf(z)), float(norm.sf(z))
        exact = False
    if alternative == "less":
        p = below
    elif alternative == "greater":
        p = above
    else:
        p = min(1.0, 2.0 * min(below, above))
    return PairedTest(p=p, pairs=n, lowered=lowered, exact=exact)


def holm(p: ArrayLike) -> FloatArray:
    """Holm's step-down adjusted p-values for one family of tests (same order as given).

    The k-th smallest of m p-values becomes max over j ≤ k of min(1, (m − j + 1)·p₍ⱼ₎); a test
    is significant at family-wise level α when its adjusted p ≤ α. NaN stays NaN and is not
    counted in m (a test that could not run).
    """
    values = np.asarray(p, dtype=np.float64).ravel()
    result = np.full(values.shape, np.nan)
    present = np.flatnonzero(~np.isnan(values))
    m = present.size
    if m == 0:
        return result
    order = present[np.argsort(values[present], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * values[order])
    result[order] = np.maximum.accumulate(scaled)
    return result


def p_values(better: ArrayLike, worse: ArrayLike) -> FloatArray:
    """One-sided Mann–Whitney U p-values that ``better`` has lower costs, every column pair.

    Args:
        better: ``[K, n]`` costs, K columns of n trials (or ``[n]`` for one column).
        worse: ``[J, m]`` costs (or ``[m]``).

    Returns:
        ``[K, J]`` p-values; entry (k, j) compares ``better[k]`` with ``worse[j]``. NaN where
        either side has no trials or a NaN.
    """
    from scipy.stats import mannwhitneyu

    b = np.atleast_2d(np.asarray(better, dtype=np.float64))
    w = np.atleast_2d(np.asarray(worse, dtype=np.float64))
    result = np.full((b.shape[0], w.shape[0]), np.nan)
    if b.shape[1] == 0 or w.shape[1] == 0:
        return result
    # One call per pair, not one broadcast call: scipy picks the exact or the asymptotic method
    # once for the whole batch (a tie in any pair makes every pair asymptotic), so a batched
    # p-value would depend on the other columns. Tables have a handful of columns.
    for k, j in np.ndindex(result.shape):
        # nan_policy="propagate": a comparison with a missing trial is NaN, never significant.
        result[k, j] = mannwhitneyu(b[k], w[j], alternative="less").pvalue
    return result


def significant(p: ArrayLike, alpha: float = ALPHA) -> BoolArray:
    """p ≤ α, elementwise; NaN is not significant."""
    values = np.asarray(p, dtype=np.float64)
    result: BoolArray = np.nan_to_num(values, nan=np.inf) <= alpha
    return result


def outperforms_every_column(
    better: ArrayLike, others: Sequence[ArrayLike], alpha: float = ALPHA
) -> BoolArray:
    """For each column k of ``better``: significantly lower than every column of every other.

    Table 1's rule: bold is ``outperforms_every_column(ensemble, [single])``, the star is
    ``outperforms_every_column(diverse, [single, non_diverse])``.

    Returns:
        ``[K]`` booleans.
    """
    b = np.atleast_2d(np.asarray(better, dtype=np.float64))
    marks = np.ones(b.shape[0], dtype=bool)
    for other in others:
        marks &= significant(p_values(b, other), alpha).all(axis=1)
    return marks


def outperforms_same_column(better: ArrayLike, worse: ArrayLike, alpha: float = ALPHA) -> BoolArray:
    """For each column k: p(better_k < worse_k) ≤ α (Table 2's bold, §5.2's comparisons)."""
    return significant(same_column_p_values(better, worse), alpha)


def same_column_p_values(better: ArrayLike, worse: ArrayLike) -> FloatArray:
    """``[K]`` one-sided p-values of column k of ``better`` against column k of ``worse``.

    Raises:
        ValueError: if the two have different numbers of columns.
    """
    b = np.atleast_2d(np.asarray(better, dtype=np.float64))
    w = np.atleast_2d(np.asarray(worse, dtype=np.float64))
    if b.shape[0] != w.shape[0]:
        raise ValueError(f"column counts differ: {b.shape[0]} and {w.shape[0]}")
    result: FloatArray = np.diagonal(p_values(b, w)).copy()
    return result


@dataclass(frozen=True)
class Table1Marks:
    """Table 1's marks per column, for the ensembles' rows."""

    bold: Mapping[str, BoolArray]
    """Ensemble name → ``[K]``: outperforms the Single Policy's every column."""
    star: BoolArray
    """``[K]``: the diverse ensemble outperforms every other method in every column."""


def table1_marks(
    single: ArrayLike, ensembles: Mapping[str, ArrayLike], diverse: str, alpha: float = ALPHA
) -> Table1Marks:
    """Bold and star of paper 000's Table 1.

    Args:
        single: ``[K, trials]`` Single Policy costs.
        ensembles: name → ``[K, trials]`` costs of each ensemble row (σ-weighted).
        diverse: the key of ``ensembles`` that is the diverse ensemble (the one starred).
        alpha: significance level.

    Raises:
        KeyError: if ``diverse`` is not one of ``ensembles``.
    """
    bold = {name: outperforms_every_column(c, [single], alpha) for name, c in ensembles.items()}
    others = [single] + [c for name, c in ensembles.items() if name != diverse]
    star = outperforms_every_column(ensembles[diverse], others, alpha)
    return Table1Marks(bold=bold, star=star)


def mark(value: str, bold: bool, star: bool = False) -> str:
    """A Markdown cell with the paper's marks: ``**82.53***`` for bold and starred."""
    text = f"{value}*" if star else value
    return f"**{text}**" if bold else text
