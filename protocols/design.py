"""Balanced study designs as pure, seeded functions: who gets which conditions, in which method order.

Everything here is deterministic in its seed (stdlib ``random.Random``, whose integer-seeded stream is stable
across Python releases) and independent of any database: the study store freezes what these functions return.
"""

from __future__ import annotations

import hashlib
import itertools
import random
import string
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

from protocols.schema import CapabilityDesign, HumanDesign, Protocol, SimBenchmarkDesign


@dataclass(frozen=True, kw_only=True)
class BlockPlan:
    """One condition: a garment x motion (plus parameters) run once with every method, in `methods` order."""

    index: int  # 1-based within the participant slot
    garment: str
    motion: str
    methods: tuple[str, ...]
    motion_seed: int  # the same motion sequence for every method of this condition
    params: dict[str, float | str] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class SlotPlan:
    """A planned participant: filled by the next enrolment, in slot order."""

    slot: int  # 1-based
    blocks: tuple[BlockPlan, ...]
    body_model: str | None = None  # simulation benchmark: the virtual participant's body


@dataclass(frozen=True, kw_only=True)
class BalanceReport:
    """What the design achieved, so a person can see how even it is (and whether it is exact)."""

    cell_counts: dict[str, int]  # "garment|motion" -> number of conditions
    garment_counts: dict[str, int]
    motion_counts: dict[str, int]
    position_counts: dict[str, dict[int, int]]  # method -> {1-based position: count}
    carryover_counts: dict[str, int]  # "a>b" (b right after a) -> count
    exact_cells: bool  # every garment x motion cell equally often
    position_spread: int  # max - min of position counts over methods and positions
    carryover_spread: int  # max - min over ordered method pairs

    def summary(self) -> str:
        cells = sorted(set(self.cell_counts.values()))
        return (
            f"cells {'exact' if self.exact_cells else 'uneven'} (counts {cells}), "
            f"garments {sorted(set(self.garment_counts.values()))}, motions {sorted(set(self.motion_counts.values()))}, "
            f"position spread {self.position_spread}, carry-over spread {self.carryover_spread}"
        )


@dataclass(frozen=True, kw_only=True)
class Schedule:
    slots: tuple[SlotPlan, ...]
    method_codes: dict[str, str]  # method key -> blinded code (A, B, ...)
    balance: BalanceReport
    seed: int

    @property
    def n_trials(self) -> int:
        return sum(len(b.methods) for s in self.slots for b in s.blocks)


# ---------------------------------------------------------------------------------------------------------------
# Garment x motion assignment


def assign_conditions(
    n_participants: int,
    garments: Sequence[str],
    garments_per_participant: int,
    motions: Sequence[str],
    motions_per_participant: int,
    rng: random.Random,
) -> list[list[tuple[str, str]]]:
    """Give each participant a garment subset x motion subset so every garment x motion cell is equally used.

    Exact construction (used when it exists): every k-subset of garments is used by the same number of
    participants, and within each such group the motions are split into disjoint subsets that cover every motion
    once. Then cell (g, m) is used C(G-1, k_g-1) times for every g, m. The canonical protocol (9 participants,
    2 of 3 garments, 2 of 6 motions) is exactly this case: 3 garment pairs x 3 motion pairs, each cell twice.
    Otherwise a seeded local search finds the most even assignment it can; ``balance_report`` says how even.
    Returns per participant the list of (garment, motion) conditions.
    """
    g_sets = list(itertools.combinations(range(len(garments)), garments_per_participant))
    group = len(motions) // motions_per_participant
    if len(motions) % motions_per_participant == 0 and n_participants == len(g_sets) * group:
        plan = _exact_assignment(g_sets, len(motions), motions_per_participant, rng)
    else:
        plan = _searched_assignment(
            n_participants,
            len(garments),
            garments_per_participant,
            len(motions),
            motions_per_participant,
            rng,
        )
    rng.shuffle(plan)
    return [[(garments[g], motions[m]) for g in gs for m in ms] for gs, ms in plan]


def _exact_assignment(
    g_sets: list[tuple[int, ...]], n_motions: int, k_m: int, rng: random.Random
) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    # Prefer partitions that repeat no motion subset across groups, so no two participants share both a garment
    # set and a motion set pattern more than needed; a handful of seeded tries suffices for small designs.
    used: set[tuple[int, ...]] = set()
    plan: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
    for gs in g_sets:
        best: list[tuple[int, ...]] | None = None
        for _ in range(200):
            order = list(range(n_motions))
            rng.shuffle(order)
            parts = [tuple(sorted(order[i : i + k_m])) for i in range(0, n_motions, k_m)]
            if best is None or sum(p in used for p in parts) < sum(p in used for p in best):
                best = parts
            if not any(p in used for p in parts):
                break
        assert best is not None
        used.update(best)
        plan.extend((gs, ms) for ms in best)
    return plan


def _searched_assignment(
    n: int, n_g: int, k_g: int, n_m: int, k_m: int, rng: random.Random, iterations: int = 4000
) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    g_options = list(itertools.combinations(range(n_g), k_g))
    m_options = list(itertools.combinations(range(n_m), k_m))

    def cost(plan: list[tuple[tuple[int, ...], tuple[int, ...]]]) -> tuple[int, int, int, int]:
        cells = Counter((g, m) for gs, ms in plan for g in gs for m in ms)
        counts = [cells.get((g, m), 0) for g in range(n_g) for m in range(n_m)]
        gc = Counter(g for gs, _ in plan for g in gs)
        mc = Counter(m for _, ms in plan for m in ms)
        g_counts = [gc.get(g, 0) for g in range(n_g)]
        m_counts = [mc.get(m, 0) for m in range(n_m)]
        return (
            max(counts) - min(counts),
            max(g_counts) - min(g_counts),
            max(m_counts) - min(m_counts),
            sum(c * c for c in counts),
        )

    # Start from a cyclic plan (already close to even), then improve by single-participant moves.
    plan = [
        (g_options[i % len(g_options)], m_options[(i * 7 + i // len(g_options)) % len(m_options)])
        for i in range(n)
    ]
    best_cost = cost(plan)
    for _ in range(iterations):
        i = rng.randrange(n)
        old = plan[i]
        plan[i] = (rng.choice(g_options), old[1]) if rng.random() < 0.5 else (old[0], rng.choice(m_options))
        c = cost(plan)
        if c <= best_cost:
            best_cost = c
        else:
            plan[i] = old
    return plan


# ---------------------------------------------------------------------------------------------------------------
# Method order


def williams_sequences(n: int) -> list[list[int]]:
    """Williams (1949) carry-over-balanced sequences of n treatments.

    Even n: one n x n Latin square in which every ordered pair of distinct treatments is adjacent exactly once.
    Odd n: that square and its mirror image (2n rows); together every ordered pair is adjacent exactly twice.
    Rows are ordered so that the first n rows form a Latin square (each treatment once in each position).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    first = [0]
    lo, hi = 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    square = [[(x + r) % n for x in first] for r in range(n)]
    if n % 2 == 0:
        return square
    return square + [list(reversed(row)) for row in square]


def method_orders(n_blocks: int, methods: Sequence[str], rng: random.Random) -> list[tuple[str, ...]]:
    """Method order for each of `n_blocks` condition blocks: Williams sequences cycled, seeded relabelling.

    The cycle starts at the beginning of a Latin square (a seeded choice of the square), so any number of
    blocks gets position counts that differ by at most one: the most even achievable.
    """
    labels = list(methods)
    rng.shuffle(labels)
    seqs = williams_sequences(len(labels))
    n = len(labels)
    start = rng.choice([0, n]) if len(seqs) > n else 0
    return [tuple(labels[i] for i in seqs[(start + b) % len(seqs)]) for b in range(n_blocks)]


def motion_seed(study_seed: int, slot: int, block: int) -> int:
    """A 31-bit seed for one condition's motion sequence, shared by every method of that condition."""
    digest = hashlib.sha256(f"motion:{study_seed}:{slot}:{block}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFF_FFFF


def blinded_codes(methods: Sequence[str], rng: random.Random) -> dict[str, str]:
    """A blinded letter per method (A, B, ...), drawn per study so codes carry no information across studies."""
    if len(methods) > 26:
        raise ValueError(f"at most 26 methods can get letter codes, got {len(methods)}")
    letters = list(string.ascii_uppercase[: len(methods)])
    rng.shuffle(letters)
    return dict(zip(methods, letters, strict=True))


# ---------------------------------------------------------------------------------------------------------------
# Whole schedules per protocol kind


def build_schedule(protocol: Protocol, seed: int) -> Schedule:
    """The frozen schedule of a study: participant slots, their condition blocks and method orders."""
    if not 0 <= seed < 2**63:
        raise ValueError(f"seed must be in [0, 2**63), got {seed}")
    design = protocol.spec.design
    builder = _BUILDERS[type(design)]
    rng = random.Random(seed)
    slots = builder(design, rng, seed)
    codes = blinded_codes(design.methods, random.Random(seed ^ 0x5EED_C0DE))
    return Schedule(
        slots=tuple(slots), method_codes=codes, balance=balance_report(slots, design.methods), seed=seed
    )


def _human(design: HumanDesign, rng: random.Random, seed: int) -> list[SlotPlan]:
    conditions = assign_conditions(
        design.participants,
        design.garments,
        design.garments_per_participant,
        design.motions,
        design.motions_per_participant,
        rng,
    )
    for conds in conditions:
        rng.shuffle(conds)  # which condition comes first is randomised per participant
    n_blocks = sum(len(c) for c in conditions)
    orders = iter(method_orders(n_blocks, design.methods, rng))
    return [
        SlotPlan(
            slot=s,
            blocks=tuple(
                BlockPlan(
                    index=b, garment=g, motion=m, methods=next(orders), motion_seed=motion_seed(seed, s, b)
                )
                for b, (g, m) in enumerate(conds, start=1)
            ),
        )
        for s, conds in enumerate(conditions, start=1)
    ]


def _capability(design: CapabilityDesign, rng: random.Random, seed: int) -> list[SlotPlan]:
    cells = [
        (m, a, f)
        for m in design.motions
        for a in design.amplitudes_cm
        for f in design.frequencies_hz
        for _ in range(design.repetitions_per_participant)
    ]
    slots_cells = []
    for _ in range(design.participants):
        order = cells[:]
        rng.shuffle(order)
        slots_cells.append(order)
    orders = iter(method_orders(sum(len(c) for c in slots_cells), design.methods, rng))
    return [
        SlotPlan(
            slot=s,
            blocks=tuple(
                BlockPlan(
                    index=b,
                    garment=design.garment,
                    motion=m,
                    methods=next(orders),
                    motion_seed=motion_seed(seed, s, b),
                    params={"amplitude_cm": a, "frequency_hz": f},
                )
                for b, (m, a, f) in enumerate(order, start=1)
            ),
        )
        for s, order in enumerate(slots_cells, start=1)
    ]


def _sim_benchmark(design: SimBenchmarkDesign, rng: random.Random, seed: int) -> list[SlotPlan]:
    # Scenarios per speed: each factor's levels are dealt out as evenly as possible (counts within one of each
    # other) and shuffled independently, so marginals are balanced and the combinations are random.
    n = design.trials_per_method_and_speed

    def dealt(levels: Sequence[str]) -> list[str]:
        seq = [levels[i % len(levels)] for i in range(n)]
        first = list(levels)
        rng.shuffle(first)  # which levels get the one extra trial is random too
        seq = [first[levels.index(x)] for x in seq]
        rng.shuffle(seq)
        return seq

    per_body: dict[str, list[dict]] = {b: [] for b in design.body_models}
    for speed in design.speeds_rad_s:
        for body, garment, motion in zip(
            dealt(design.body_models), dealt(design.garments), dealt(design.motions), strict=True
        ):
            per_body[body].append(
                {
                    "garment": garment,
                    "motion": motion,
                    "speed_rad_s": float(speed),
                    "shoulder_deg": round(rng.uniform(0.0, design.shoulder_range_deg), 3),
                    "elbow_deg": round(rng.uniform(0.0, design.elbow_range_deg), 3),
                }
            )
    n_blocks = sum(len(v) for v in per_body.values())
    orders = iter(method_orders(n_blocks, design.methods, rng))
    slots = []
    for s, body in enumerate(design.body_models, start=1):
        scenarios = per_body[body]
        rng.shuffle(scenarios)
        blocks = []
        for b, sc in enumerate(scenarios, start=1):
            params = {k: v for k, v in sc.items() if k not in ("garment", "motion")}
            params["body_model"] = body
            blocks.append(
                BlockPlan(
                    index=b,
                    garment=sc["garment"],
                    motion=sc["motion"],
                    methods=next(orders),
                    motion_seed=motion_seed(seed, s, b),
                    params=params,
                )
            )
        slots.append(SlotPlan(slot=s, blocks=tuple(blocks), body_model=body))
    return slots


_BUILDERS = {HumanDesign: _human, CapabilityDesign: _capability, SimBenchmarkDesign: _sim_benchmark}


def balance_report(slots: Sequence[SlotPlan], methods: Sequence[str]) -> BalanceReport:
    blocks = [b for s in slots for b in s.blocks]
    cells = Counter(f"{b.garment}|{b.motion}" for b in blocks)
    garments = Counter(b.garment for b in blocks)
    motions = Counter(b.motion for b in blocks)
    positions: dict[str, dict[int, int]] = {m: dict.fromkeys(range(1, len(methods) + 1), 0) for m in methods}
    carry: Counter[str] = Counter({f"{a}>{b}": 0 for a in methods for b in methods if a != b})
    for blk in blocks:
        for pos, m in enumerate(blk.methods, start=1):
            positions[m][pos] += 1
        for a, b in itertools.pairwise(blk.methods):
            carry[f"{a}>{b}"] += 1
    pos_values = [c for d in positions.values() for c in d.values()]
    carry_values = list(carry.values()) or [0]
    all_cells = {f"{g}|{m}" for g in garments for m in motions}
    cell_values = [cells.get(c, 0) for c in all_cells]
    return BalanceReport(
        cell_counts=dict(sorted(cells.items())),
        garment_counts=dict(sorted(garments.items())),
        motion_counts=dict(sorted(motions.items())),
        position_counts=positions,
        carryover_counts=dict(sorted(carry.items())),
        exact_cells=len(set(cell_values)) == 1,
        position_spread=max(pos_values) - min(pos_values),
        carryover_spread=max(carry_values) - min(carry_values),
    )
