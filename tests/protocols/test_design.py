"""Balanced designs: counted from the schedule itself, not read back from the design's own report."""

from __future__ import annotations

import itertools
import random
from collections import Counter

import pytest

from protocols.design import (
    assign_conditions,
    blinded_codes,
    build_schedule,
    method_orders,
    williams_sequences,
)
from protocols.schema import load_protocol

CANONICAL = load_protocol("canonical_motion")
SEEDS = [0, 1, 2, 3, 17, 123456789, 2**40 + 5]


def _blocks(schedule):
    return [(s, b) for s in schedule.slots for b in s.blocks]


@pytest.mark.parametrize("seed", SEEDS)
def test_canonical_schedule_is_exactly_balanced(seed: int) -> None:
    sched = build_schedule(CANONICAL, seed)
    blocks = _blocks(sched)
    methods = CANONICAL.spec.methods
    trials = [(s.slot, b.garment, b.motion, m) for s, b in blocks for m in b.methods]
    assert len(sched.slots) == 9 and len(trials) == 252

    # Each participant: 2 garments x 2 motions, fully crossed, 4 conditions, 28 trials, every method once per block.
    for slot in sched.slots:
        garments = {b.garment for b in slot.blocks}
        motions = {b.motion for b in slot.blocks}
        assert len(garments) == 2 and len(motions) == 2
        assert {(b.garment, b.motion) for b in slot.blocks} == set(itertools.product(garments, motions))
        assert sum(len(b.methods) for b in slot.blocks) == 28
        for b in slot.blocks:
            assert sorted(b.methods) == sorted(methods)

    # Every garment x motion cell exactly twice across the 9 participants.
    cells = Counter((b.garment, b.motion) for _, b in blocks)
    assert len(cells) == 18 and set(cells.values()) == {2}

    # Each method: 36 trials, 12 per garment, 6 per motion.
    per_method = Counter(m for *_, m in trials)
    assert set(per_method.values()) == {36}
    for method in methods:
        g = Counter(gar for _, gar, _, m in trials if m == method)
        mo = Counter(mot for _, _, mot, m in trials if m == method)
        assert set(g.values()) == {12} and len(g) == 3
        assert set(mo.values()) == {6} and len(mo) == 6


@pytest.mark.parametrize("seed", SEEDS)
def test_canonical_method_orders_are_as_even_as_possible(seed: int) -> None:
    sched = build_schedule(CANONICAL, seed)
    blocks = [b for _, b in _blocks(sched)]
    positions = Counter((m, pos) for b in blocks for pos, m in enumerate(b.methods))
    # 36 blocks over 7 positions: 36/7 = 5.14, so every method sits in every position 5 or 6 times.
    assert len(positions) == 49 and set(positions.values()) <= {5, 6}
    # First-order carry-over: 2 full Williams cycles give each ordered pair 4 adjacencies; the rest add 0-2.
    carry = Counter(pair for b in blocks for pair in itertools.pairwise(b.methods))
    assert len(carry) == 42 and min(carry.values()) >= 4 and max(carry.values()) <= 6


def test_motion_seed_shared_within_a_condition_and_distinct_across() -> None:
    sched = build_schedule(CANONICAL, 5)
    seeds = [b.motion_seed for _, b in _blocks(sched)]
    assert len(set(seeds)) == len(seeds) == 36
    assert all(0 <= s < 2**31 for s in seeds)


def test_same_seed_same_schedule_different_seed_different_schedule() -> None:
    a, b, c = build_schedule(CANONICAL, 11), build_schedule(CANONICAL, 11), build_schedule(CANONICAL, 12)
    assert a == b
    assert [x.blocks for x in a.slots] != [x.blocks for x in c.slots]
    assert a.method_codes != c.method_codes or [x.blocks for x in a.slots] != [x.blocks for x in c.slots]


def test_blinded_codes_are_a_permutation_and_vary_with_the_seed() -> None:
    methods = CANONICAL.spec.methods
    seen = set()
    for seed in range(20):
        codes = build_schedule(CANONICAL, seed).method_codes
        assert sorted(codes) == sorted(methods) and sorted(codes.values()) == list("ABCDEFG")
        seen.add(tuple(codes[m] for m in methods))
    assert len(seen) > 10
    with pytest.raises(ValueError, match="at most 26"):
        blinded_codes([str(i) for i in range(27)], random.Random(0))


@pytest.mark.parametrize("n", range(2, 10))
def test_williams_sequences_are_carryover_balanced(n: int) -> None:
    seqs = williams_sequences(n)
    assert len(seqs) == (n if n % 2 == 0 else 2 * n)
    for row in seqs:
        assert sorted(row) == list(range(n))
    # The first n rows form a Latin square.
    for pos in range(n):
        assert sorted(row[pos] for row in seqs[:n]) == list(range(n))
    pairs = Counter(p for row in seqs for p in itertools.pairwise(row))
    assert len(pairs) == n * (n - 1)
    assert set(pairs.values()) == {1 if n % 2 == 0 else 2}


@pytest.mark.parametrize("n_blocks", [1, 5, 7, 13, 14, 20, 36, 100])
def test_method_orders_position_counts_differ_by_at_most_one(n_blocks: int) -> None:
    methods = [f"m{i}" for i in range(7)]
    orders = method_orders(n_blocks, methods, random.Random(n_blocks))
    assert len(orders) == n_blocks
    counts = Counter((m, pos) for o in orders for pos, m in enumerate(o))
    values = [counts.get((m, p), 0) for m in methods for p in range(7)]
    assert max(values) - min(values) <= 1


@pytest.mark.parametrize(
    ("n", "g", "kg", "m", "km"),
    [(6, 3, 2, 6, 2), (10, 3, 2, 6, 2), (4, 3, 1, 4, 2), (12, 4, 2, 6, 3)],
)
def test_other_sizes_are_as_even_as_achievable(n: int, g: int, kg: int, m: int, km: int) -> None:
    garments = [f"g{i}" for i in range(g)]
    motions = [f"m{i}" for i in range(m)]
    plan = assign_conditions(n, garments, kg, motions, km, random.Random(3))
    assert len(plan) == n
    for conds in plan:
        assert len(conds) == kg * km
        assert len({x for x, _ in conds}) == kg and len({y for _, y in conds}) == km
    cells = Counter(c for conds in plan for c in conds)
    counts = [cells.get((x, y), 0) for x in garments for y in motions]
    total = n * kg * km
    # The floor/ceiling of the mean is the best any design can do; these small cases reach it.
    assert min(counts) >= total // (g * m) and max(counts) <= -(-total // (g * m))
    garment_counts = Counter(x for conds in plan for x, _ in set((a, None) for a, _ in conds))
    assert max(garment_counts.values()) - min(garment_counts.values()) <= 1


def test_five_participants_reach_the_proven_minimum_of_empty_cells() -> None:
    # 5 participants x (2 of 3 garments) x (2 of 6 motions): a participant covers 2 of a motion's 3 cells, so
    # covering a motion fully needs 2 participants; 6 motions need 12 participant-motions but 5 x 2 = 10 exist,
    # so at least 2 cells must stay empty. The search must find that optimum, with marginals within one.
    garments, motions = ["a", "b", "c"], list("uvwxyz")
    for seed in range(5):
        plan = assign_conditions(5, garments, 2, motions, 2, random.Random(seed))
        cells = Counter(c for conds in plan for c in conds)
        counts = [cells.get((g, m), 0) for g in garments for m in motions]
        assert counts.count(0) == 2 and max(counts) == 2
        g_counts = Counter(g for conds in plan for g in {x for x, _ in conds})
        m_counts = Counter(m for conds in plan for m in {y for _, y in conds})
        assert max(g_counts.values()) - min(g_counts.values()) <= 1
        assert max(m_counts.values()) - min(m_counts.values()) <= 1 and len(m_counts) == 6


def test_capability_schedule() -> None:
    sched = build_schedule(load_protocol("capability"), 4)
    blocks = [b for _, b in _blocks(sched)]
    assert len(sched.slots) == 3 and sched.n_trials == 150
    cells = Counter((b.motion, b.params["amplitude_cm"], b.params["frequency_hz"]) for b in blocks)
    assert len(cells) == 50 and set(cells.values()) == {3}
    for slot in sched.slots:  # every participant does every cell once
        assert (
            len({(b.motion, b.params["amplitude_cm"], b.params["frequency_hz"]) for b in slot.blocks}) == 50
        )


def test_sim_benchmark_schedule_pairs_methods_on_the_same_scenarios() -> None:
    proto = load_protocol("sim_benchmark")
    sched = build_schedule(proto, 9)
    blocks = [b for _, b in _blocks(sched)]
    assert sched.n_trials == 1470 and len(blocks) == 210
    for speed in (0.0, 1.0, 2.0):
        at = [b for b in blocks if b.params["speed_rad_s"] == speed]
        assert len(at) == 70
        per_method = Counter(m for b in at for m in b.methods)
        assert set(per_method.values()) == {70} and len(per_method) == 7  # every method runs every scenario
        assert set(Counter(b.motion for b in at).values()) == {7}
        assert sorted(Counter(b.params["body_model"] for b in at).values()) == [17, 17, 18, 18]
        assert sorted(Counter(b.garment for b in at).values()) == [23, 23, 24]
        for b in at:
            assert 0 <= b.params["shoulder_deg"] <= 45 and 0 <= b.params["elbow_deg"] <= 45
    for slot in sched.slots:
        assert {b.params["body_model"] for b in slot.blocks} == {slot.body_model}


def test_seed_must_be_nonnegative() -> None:
    with pytest.raises(ValueError, match="seed"):
        build_schedule(CANONICAL, -1)
