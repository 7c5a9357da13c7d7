"""Update policies of the hybrid forest: small composable rules.

A policy answers three questions for each new gait cycle:

1. **trigger** -- does the cycle cause an update? (:class:`ThresholdPolicy`, :class:`AlwaysUpdate`)
2. **shape** -- how many trees, how deep, with which integer weight? (:class:`WeightedSegments`)
3. **settle** -- after adding the new segment, what is dropped? (:class:`DropOldest`,
   :class:`DropMostRedundant`, :class:`Consolidate`) and is a budget exceeded? (:class:`CountBudget`:
   :func:`TreeBudget`, :func:`NodeBudget`)

**Consolidation** (:class:`Consolidate`, ``consolidate:K[rROWS]``) is the drop rule that bounds flash
without ending personalisation: the model keeps the strides of its last ``K`` updates and every update
refits *one* segment of the policy's shape on all of them (pooled, at most ``ROWS`` rows and the
fitter's row capacity: :func:`pool_strides`), replacing every earlier update segment. The model is then always the base
plus one segment of fixed shape, at most ``n_trees · min(2^(depth+1) − 1, 2·rows − 1)`` nodes
(:meth:`Consolidate.max_nodes`), however many updates it has seen.

Rules combine with :class:`Compose` or the ``&`` operator; a composition holds at most one
trigger, one shape and one drop rule, and any number of budgets. Missing parts take defaults:
trigger ``ThresholdPolicy(DEFAULT_ZETA)`` (the study's rule: update iff R² < ζ), shape = the
estimator's ``update_n_estimators`` / ``update_max_depth`` with weight 1, no drop rule.

**Budgets.** When the model with the new segment would exceed a budget:

* without a drop rule, the update is **refused** (the new segment is discarded, nothing is
  dropped, ``UpdateReport.reason`` says which budget);
* with a drop rule, older update segments are dropped in that rule's order (oldest first, or
  most redundant first) until the model fits; if it still does not fit with only the base and
  the new segment, the update is refused and nothing is dropped. The base segment and the new
  segment are never dropped.

``policy.spec`` is a string such as ``"threshold:0.95,weighted:20x5,tree-budget:600,drop-oldest:3"``
and :func:`policy_from_spec` parses it back (round trip), for the CLI and model files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar, Sequence

import numpy as np

from ..core.errors import ForestgenError
from ..core.limits import LoaderLimits

DEFAULT_ZETA = 0.95


class PolicyError(ForestgenError):
    """A policy specification that cannot be parsed or combined."""


@dataclass(frozen=True)
class SegmentShape:
    """Shape of a new update segment."""

    n_trees: int
    max_depth: int
    weight: int = 1


@dataclass(frozen=True)
class Settlement:
    """Outcome of :meth:`Compose.settle`: the segments to keep, or a refusal."""

    accepted: bool
    segments: list  # list[Segment]; the unchanged input segments when refused
    dropped_seqs: tuple[int, ...]
    reason: str


# Per-segment mean predictions on the new cycle, keyed by segment ``seq``.
SegmentMeans = Callable[[], dict]


class Rule:
    """Base of all policy rules; ``kind`` is 'trigger', 'shape', 'drop' or 'budget'."""

    kind: ClassVar[str] = ""
    name: ClassVar[str] = ""

    @property
    def spec(self) -> str:
        raise NotImplementedError

    def __and__(self, other: "Rule") -> "Compose":
        return Compose(*_rules_of(self), *_rules_of(other))

    def _composed(self) -> "Compose":
        return Compose(self)

    # A single rule behaves like a composition of itself (defaults fill the rest).
    def should_update(self, r2: float) -> tuple[bool, str]:
        return self._composed().should_update(r2)

    def segment_shape(self, n_trees: int, max_depth: int) -> SegmentShape:
        return self._composed().segment_shape(n_trees, max_depth)

    def settle(self, segments: Sequence, new_seq: int, segment_means: SegmentMeans) -> Settlement:
        return self._composed().settle(segments, new_seq, segment_means)


def _rules_of(rule: Rule) -> tuple[Rule, ...]:
    if isinstance(rule, Compose):
        return rule.rules
    if not isinstance(rule, Rule):
        raise PolicyError(f"cannot combine a policy with {type(rule).__name__}")
    return (rule,)


def _positive_int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise PolicyError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class ThresholdPolicy(Rule):
    """Update iff the model's R² on the cycle is below ``zeta`` (ζ = 1.0: almost always)."""

    zeta: float = DEFAULT_ZETA
    kind: ClassVar[str] = "trigger"
    name: ClassVar[str] = "threshold"

    def __post_init__(self) -> None:
        if isinstance(self.zeta, bool) or not isinstance(self.zeta, (int, float)) or not np.isfinite(self.zeta):
            raise PolicyError(f"threshold zeta must be a finite number, got {self.zeta!r}")
        if not -1.0 <= self.zeta <= 1.0:
            raise PolicyError(f"threshold zeta is an R² level in -1..1 (1.0: update on almost every cycle), "
                              f"got {self.zeta!r}")
        object.__setattr__(self, "zeta", float(self.zeta))

    @property
    def spec(self) -> str:
        return f"threshold:{self.zeta!r}"

    def decide(self, r2: float) -> tuple[bool, str]:
        if r2 < self.zeta:
            return True, f"R² {r2:.3f} < ζ {self.zeta:g}"
        return False, f"R² {r2:.3f} >= ζ {self.zeta:g}: no update"


@dataclass(frozen=True)
class AlwaysUpdate(Rule):
    """Update on every cycle."""

    kind: ClassVar[str] = "trigger"
    name: ClassVar[str] = "always"

    @property
    def spec(self) -> str:
        return "always"

    def decide(self, r2: float) -> tuple[bool, str]:
        return True, "always update"


@dataclass(frozen=True)
class WeightedSegments(Rule):
    """New segments of ``n_trees`` trees with integer ``weight`` (20 trees × 5 ≈ the pull of 100)."""

    n_trees: int
    weight: int = 1
    max_depth: int | None = None  # None: the estimator's update_max_depth
    kind: ClassVar[str] = "shape"
    name: ClassVar[str] = "weighted"

    def __post_init__(self) -> None:
        limits = LoaderLimits()
        _positive_int(self.n_trees, "weighted: number of trees")
        _positive_int(self.weight, "weighted: weight")
        if self.n_trees > limits.max_total_trees:
            raise PolicyError(f"weighted: at most {limits.max_total_trees} trees per segment (the update loader's "
                              f"tree budget, LoaderLimits.max_total_trees), got {self.n_trees}")
        if self.weight > 65535:
            raise PolicyError(f"weighted: weight must fit uint16 (<= 65535), got {self.weight}")
        if self.max_depth is not None:
            _positive_int(self.max_depth, "weighted: max depth")
            if self.max_depth > limits.max_depth:
                raise PolicyError(f"weighted: depth at most {limits.max_depth} (the update loader's default depth "
                                  f"limit, LoaderLimits.max_depth), got d{self.max_depth}")

    @property
    def spec(self) -> str:
        depth = "" if self.max_depth is None else f"d{self.max_depth}"
        return f"weighted:{self.n_trees}x{self.weight}{depth}"

    def shape(self, n_trees: int, max_depth: int) -> SegmentShape:
        return SegmentShape(self.n_trees, max_depth if self.max_depth is None else self.max_depth, self.weight)


@dataclass(frozen=True)
class CountBudget(Rule):
    """At most ``limit`` trees or nodes in the whole model (base included); ``unit`` is "trees" or
    "nodes" (a proxy of flash: one 32-bit word per node). Built by :func:`TreeBudget` / :func:`NodeBudget`."""

    unit: str
    limit: int
    kind: ClassVar[str] = "budget"
    UNITS: ClassVar[dict[str, str]] = {"trees": "n_trees", "nodes": "n_nodes"}  # unit -> Segment attribute

    def __post_init__(self) -> None:
        if self.unit not in self.UNITS:
            raise PolicyError(f"a count budget counts {' or '.join(self.UNITS)}, got {self.unit!r}")
        _positive_int(self.limit, f"{self.name}")

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"{self.unit[:-1]}-budget"

    @property
    def spec(self) -> str:
        return f"{self.name}:{self.limit}"

    def excess(self, segments: Sequence) -> str | None:
        total = sum(getattr(s, self.UNITS[self.unit]) for s in segments)
        return None if total <= self.limit else f"{self.unit[:-1]} budget {self.limit} exceeded ({total} {self.unit})"


def TreeBudget(max_trees: int) -> CountBudget:  # noqa: N802 - the rule's public name
    """At most ``max_trees`` trees in the whole model (spec ``tree-budget:N``)."""
    return CountBudget("trees", max_trees)


def NodeBudget(max_nodes: int) -> CountBudget:  # noqa: N802 - the rule's public name
    """At most ``max_nodes`` nodes in the whole model (spec ``node-budget:N``)."""
    return CountBudget("nodes", max_nodes)


@dataclass(frozen=True)
class _DropRule(Rule):
    """A drop rule: keep at most ``keep`` update segments (the base is never dropped); ``victim`` picks."""

    keep: int
    kind: ClassVar[str] = "drop"

    def __post_init__(self) -> None:
        _positive_int(self.keep, f"{self.name}: number of update segments to keep")

    @property
    def spec(self) -> str:
        return f"{self.name}:{self.keep}"


@dataclass(frozen=True)
class DropOldest(_DropRule):
    """Keep the ``keep`` newest update segments (the base is never dropped)."""

    name: ClassVar[str] = "drop-oldest"

    def victim(self, candidates: Sequence, segments: Sequence, segment_means: SegmentMeans):
        return min(candidates, key=lambda s: s.seq)


@dataclass(frozen=True)
class Consolidate(Rule):
    """Refit one segment on the stored strides of the last ``strides`` updates, at most ``rows`` rows
    (None: the fitter's capacity), replacing every earlier update segment (a drop rule that keeps 1:
    the new, consolidated segment)."""

    strides: int
    rows: int | None = None
    kind: ClassVar[str] = "drop"
    name: ClassVar[str] = "consolidate"
    keep: ClassVar[int] = 1

    def __post_init__(self) -> None:
        _positive_int(self.strides, "consolidate: number of strides to keep")
        if self.rows is not None and _positive_int(self.rows, "consolidate: rows") < 2 * self.strides:
            raise PolicyError(f"consolidate: {self.rows} rows leave fewer than 2 per stride of {self.strides}")

    @property
    def spec(self) -> str:
        return f"{self.name}:{self.strides}" + ("" if self.rows is None else f"r{self.rows}")

    def row_cap(self, fitter_rows: int | None) -> int | None:
        """The rows a refit may take: this rule's cap and the fitter's capacity, the smaller."""
        caps = [r for r in (self.rows, fitter_rows) if r is not None]
        return min(caps) if caps else None

    def victim(self, candidates: Sequence, segments: Sequence, segment_means: SegmentMeans):
        return min(candidates, key=lambda s: s.seq)

    @staticmethod
    def max_nodes(n_trees: int, max_depth: int, rows: int) -> int:
        """The most nodes the consolidated segment can have: per tree a full binary tree of
        ``max_depth`` or, with one row per leaf at most, ``2·rows − 1``."""
        return int(n_trees) * min(2 ** (int(max_depth) + 1) - 1, 2 * int(rows) - 1)


def consolidation(policy: Rule) -> Consolidate | None:
    """The :class:`Consolidate` rule of ``policy``, or None."""
    drop = policy if isinstance(policy, Consolidate) else policy.drop if isinstance(policy, Compose) else None
    return drop if isinstance(drop, Consolidate) else None


def pool_strides(strides: Sequence[tuple[np.ndarray, np.ndarray]], max_rows: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The rows a consolidated segment is fitted on: every stride's rows, or, when they exceed
    ``max_rows`` (the fitter's capacity, e.g. 256 for the device's integer fitter), the same number
    of evenly spaced rows of each stride (``max_rows // len(strides)``, first and last included)."""
    if not strides:
        raise PolicyError("consolidation needs at least one stored stride")
    total = sum(len(y) for _, y in strides)
    if max_rows is None or total <= max_rows:
        return np.vstack([X for X, _ in strides]), np.concatenate([y for _, y in strides])
    per = max_rows // len(strides)
    if per < 2:
        raise PolicyError(f"consolidate: {len(strides)} strides leave {per} rows each within the fitter's "
                          f"{max_rows} rows; keep fewer strides")
    picks = [np.unique(np.rint(np.linspace(0, len(y) - 1, min(per, len(y)))).astype(np.int64)) for _, y in strides]
    return (np.vstack([X[i] for (X, _), i in zip(strides, picks)]),
            np.concatenate([y[i] for (_, y), i in zip(strides, picks)]))


@dataclass(frozen=True)
class DropMostRedundant(_DropRule):
    """Keep ``keep`` update segments; drop the one whose predictions on the new cycle correlate
    most with the (weighted) mean prediction of all other segments. A constant-prediction
    segment counts as fully redundant (correlation 1)."""

    name: ClassVar[str] = "drop-redundant"

    def victim(self, candidates: Sequence, segments: Sequence, segment_means: SegmentMeans):
        means = segment_means()
        scores = {c.seq: redundancy(c, segments, means) for c in candidates}
        return max(candidates, key=lambda s: (scores[s.seq], -s.seq))


def redundancy(candidate, segments: Sequence, means: dict) -> float:
    """Correlation of ``candidate``'s mean prediction with the weighted mean of the other segments."""
    rest = [s for s in segments if s.seq != candidate.seq]
    pulls = np.array([s.weight * s.n_trees for s in rest], dtype=np.float64)
    rest_mean = np.stack([means[s.seq] for s in rest]).T @ pulls / pulls.sum()
    own = means[candidate.seq]
    if np.ptp(own) == 0.0 or np.ptp(rest_mean) == 0.0:
        return 1.0
    return float(np.corrcoef(own, rest_mean)[0, 1])


class Compose(Rule):
    """A combination of rules: at most one trigger, one shape and one drop rule; any budgets."""

    kind: ClassVar[str] = "compose"

    def __init__(self, *rules: Rule) -> None:
        flat: list[Rule] = []
        for rule in rules:
            flat.extend(_rules_of(rule))
        for kind in ("trigger", "shape", "drop"):
            same = [r.spec for r in flat if r.kind == kind]
            if len(same) > 1:
                raise PolicyError(f"a policy can hold only one {kind} rule, got {', '.join(same)}")
        self.rules: tuple[Rule, ...] = tuple(flat)

    def _one(self, kind: str):
        return next((r for r in self.rules if r.kind == kind), None)

    @property
    def trigger(self) -> Rule:
        return self._one("trigger") or ThresholdPolicy(DEFAULT_ZETA)

    @property
    def drop(self):
        return self._one("drop")

    @property
    def budgets(self) -> list[Rule]:
        return [r for r in self.rules if r.kind == "budget"]

    @property
    def spec(self) -> str:
        return ",".join(r.spec for r in self.rules)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Compose) and self.rules == other.rules

    def __hash__(self) -> int:
        return hash(self.rules)

    def __repr__(self) -> str:
        return f"Compose({', '.join(map(repr, self.rules))})"

    def _composed(self) -> "Compose":
        return self

    def should_update(self, r2: float) -> tuple[bool, str]:
        return self.trigger.decide(r2)

    def segment_shape(self, n_trees: int, max_depth: int) -> SegmentShape:
        shape = self._one("shape")
        return shape.shape(n_trees, max_depth) if shape else SegmentShape(n_trees, max_depth, 1)

    def settle(self, segments: Sequence, new_seq: int, segment_means: SegmentMeans) -> Settlement:
        """Apply drop rules and budgets to ``segments`` (which already hold the new segment)."""
        original = list(segments)
        segs = list(segments)
        dropped: list[int] = []
        notes: list[str] = []
        drop = self.drop

        def candidates():
            return [s for s in segs if s.seq not in (0, new_seq)]

        def drop_one(why: str) -> None:
            victim = drop.victim(candidates(), segs, segment_means)
            segs[:] = [s for s in segs if s is not victim]
            dropped.append(victim.seq)
            notes.append(f"dropped {victim.label} ({why})")

        if drop is not None:
            while len(candidates()) + 1 > drop.keep and candidates():
                drop_one(f"{drop.spec}")
        for budget in self.budgets:
            while (over := budget.excess(segs)) is not None:
                if drop is None:
                    return Settlement(False, original, (), f"{over}: update refused (no drop rule)")
                if not candidates():
                    return Settlement(False, original, (), f"{over} even with only base + new segment: update refused")
                drop_one(over)
        return Settlement(True, segs, tuple(dropped), "; ".join(notes))


def _parse_weighted(arg: str) -> Rule:
    body, _, depth = arg.partition("d")
    n, sep, w = body.partition("x")
    return WeightedSegments(int(n), int(w) if sep else 1, int(depth) if depth else None)


_PARSERS: dict[str, Callable[[str], Rule]] = {
    "threshold": lambda a: ThresholdPolicy(float(a)),
    "always": lambda a: AlwaysUpdate(),
    "weighted": _parse_weighted,
    "tree-budget": lambda a: TreeBudget(int(a)),
    "node-budget": lambda a: NodeBudget(int(a)),
    "drop-oldest": lambda a: DropOldest(int(a)),
    "drop-redundant": lambda a: DropMostRedundant(int(a)),
    "consolidate": lambda a: Consolidate(int(a.partition("r")[0]), int(a.partition("r")[2]) if "r" in a else None),
}

SPEC_HELP = (
    "comma-separated rules: threshold:ZETA | always | weighted:NxW[dDEPTH] | tree-budget:N | "
    "node-budget:N | drop-oldest:K | drop-redundant:K | consolidate:K[rROWS] "
    "(e.g. threshold:0.95,weighted:20x5,tree-budget:600,drop-oldest:3)"
)


def policy_from_spec(spec: str) -> Rule:
    """Parse a policy string (see :data:`SPEC_HELP`); the inverse of ``policy.spec``."""
    if not isinstance(spec, str) or not spec.strip():
        raise PolicyError(f"empty policy specification; expected {SPEC_HELP}")
    rules: list[Rule] = []
    for part in spec.split(","):
        name, sep, arg = part.strip().partition(":")
        parser = _PARSERS.get(name)
        if parser is None:
            raise PolicyError(f"unknown policy rule {name!r} in {spec!r}; expected {SPEC_HELP}")
        if (name == "always") == bool(sep):
            raise PolicyError(f"policy rule {part.strip()!r} has a missing or extra argument; expected {SPEC_HELP}")
        try:
            rules.append(parser(arg))
        except PolicyError:
            raise
        except ValueError:
            raise PolicyError(f"bad argument {arg!r} for policy rule {name!r}; expected {SPEC_HELP}") from None
    return rules[0] if len(rules) == 1 else Compose(*rules)


def as_policy(policy: "Rule | str | None") -> Rule:
    """The estimator's ``policy`` parameter as a rule: None → the study's default, str → parsed."""
    if policy is None:
        return ThresholdPolicy(DEFAULT_ZETA)
    if isinstance(policy, str):
        return policy_from_spec(policy)
    if not isinstance(policy, Rule):
        raise PolicyError(f"policy must be a policy rule, a spec string or None, got {type(policy).__name__}")
    return policy
