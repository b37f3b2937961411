"""``latency="asap"`` in sim (a seeded latency model) and the ``arrival`` baseline."""

from __future__ import annotations

from typing import Any

import numpy as np

from retriever import Flow, Latest, Pipeline, Rate, Source, replay


class Cam(Source):
    def step(self, inp: Any) -> int:
        return self.tick


class Model(Flow):
    def latency_model(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(0.05, 0.15))

    def step(self, inp: Any) -> int | None:
        return None if inp.cam is None else inp.cam * 10


class Ctrl(Flow):
    def step(self, inp: Any) -> Any:
        return inp.model


def build() -> Pipeline:
    with Pipeline("A") as pipe:
        cam, model = Cam(name="cam") @ Rate(hz=20), Model(name="model") @ Rate(hz=5, latency="asap")
        cam.then(model, sync=Latest())
        model.then(Ctrl(name="ctrl") @ Rate(hz=100), sync=Latest())
    return pipe


def output_tags(res: Any) -> list[tuple[int, int]]:
    return [m.tag for m in res.messages("model.out")]


def test_asap_output_tags_come_from_the_seeded_latency_model() -> None:
    a, b = build().run(until=3.0, seed=1), build().run(until=3.0, seed=1)
    c = build().run(until=3.0, seed=2)
    tags = output_tags(a)
    assert tags == output_tags(b) != output_tags(c)
    ticks = [m.t_ns for m in a.messages("model.out")]
    delays = [(t - k) / 1e9 for (t, _), k in zip(tags, ticks, strict=True)]
    assert all(0.05 <= d <= 0.15 for d in delays) and len(set(delays)) > 3
    # the model's own rng stream is separate: its outputs do not depend on the seed
    assert [m.value for m in a.messages("model.out")] == [m.value for m in c.messages("model.out")]
    assert replay(a).divergences == []


def test_arrival_semantics_makes_outputs_visible_at_production() -> None:
    snap = build().run(until=1.0, seed=0)
    arr = build().run(until=1.0, seed=0, semantics="arrival")
    assert arr.semantics == "arrival"
    first_snap = next(r for r in snap.steps("ctrl") if r.consumed["model"])
    first_arr = next(r for r in arr.steps("ctrl") if r.consumed["model"])
    assert first_arr.tag < first_snap.tag  # no modelled latency: seen at once


def test_trio_backend_runs_the_arrival_baseline() -> None:
    """Live, arrival time ignores the declared latency (50 ms here) and waits for no
    watermark: the controller takes the model's output at its first tick after the
    step finished, and no input is ever marked late."""

    def wiring() -> Pipeline:
        with Pipeline("L") as pipe:
            cam = Cam(name="cam") @ Rate(hz=20)
            model = Model(name="model") @ Rate(hz=5, latency=0.05)
            cam.then(model, sync=Latest())
            model.then(Ctrl(name="ctrl") @ Rate(hz=100), sync=Latest())
        return pipe

    snap = wiring().run(backend="trio", until=0.5, seed=0)
    arr = wiring().run(backend="trio", until=0.5, seed=0, semantics="arrival")
    assert arr.semantics == "arrival" and arr.backend == "trio"

    def first_age(res: Any) -> int:
        """Age (ns) of the first model output the controller consumed."""
        r = next(r for r in res.steps("ctrl") if r.consumed["model"])
        return r.tag[0] - res.message(r.consumed["model"][0]).t_ns

    assert first_age(snap) >= 50_000_000  # visible at t + L, not before
    assert first_age(arr) < 50_000_000  # seen at the first tick after the step ran
    assert all(not r.late for r in arr.steps())
