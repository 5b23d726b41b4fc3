"""``Session(precision="auto")`` (issue 17): candidates by CPU, an interleaved bounded probe, the accuracy
tie-break, and the cache. Bundles come from tests/bundle_factory (torch-free)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dex_edge.runtime import precision as P
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.session import Session
from tests.bundle_factory import make_bundle

H, W = 48, 64


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("auto") / "b", size=(H, W), openvino=True, bf16=True)


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "cache"
    monkeypatch.setenv("DEX_EDGE_CACHE_DIR", str(d))
    return d


def _support(bf16: bool, int8_fast: bool):
    return lambda: {"fp32": (True, "x"), "fp16": (True, "x"),
                    "bf16": (bf16, "bf16 ok" if bf16 else "this CPU has neither AMX (amx_bf16) nor avx512_bf16"),
                    "int8": (True, "VNNI" if int8_fast else "no VNNI/AMX-INT8: INT8 runs on plain AVX2"),
                    "int8-bf16": (bf16, "bf16 ok" if bf16 else "this CPU has neither AMX (amx_bf16) nor avx512_bf16")}


class _FakeCpu:
    def __init__(self, real, bf16: bool, int8_fast: bool) -> None:
        self.model, self.isa = real.model, real.isa
        self.precision_support = _support(bf16, int8_fast)
        self.int8_fast = lambda: int8_fast


def _cpu(monkeypatch, bf16: bool, int8_fast: bool = True):
    from dex_edge.runtime import profiling

    real = profiling.cpu_info()
    monkeypatch.setattr(profiling, "cpu_info", lambda *a, **k: _FakeCpu(real, bf16, int8_fast))


def test_auto_times_every_gated_graph_and_reports_why(bundle, monkeypatch, cache):
    _cpu(monkeypatch, bf16=True)
    s = Session(bundle, precision="auto")
    ch = s.info()["precision_choice"]
    got = {(c["backend"], c["precision"]) for c in ch["candidates"] if c["skipped"] is None}
    # bf16 is listed (the faked CPU has it); OpenVINO may still refuse to build its kernels, as under
    # ONEDNN_MAX_CPU_ISA=AVX2 on a bf16 CPU: then it is skipped with OpenVINO's reason, never a failed start
    refused = {(c["backend"], c["precision"]) for c in ch["candidates"]
               if (c["skipped"] or "").startswith("could not be loaded here: ")}
    assert refused <= {("openvino", "bf16")} and ("could not be loaded here" in ch["why"]) == bool(refused)
    assert got | refused == {("openvino", "fp32"), ("openvino", "bf16"), ("onnxruntime", "fp32")}
    timed = [c for c in ch["candidates"] if c["skipped"] is None]
    rounds = {len(c["times_ms"]) for c in timed}
    assert len(rounds) == 1 and 1 <= rounds.pop() <= P.MAX_ROUNDS       # interleaved: the same count each
    assert (s.backend_name, s.precision) == (ch["backend"], ch["precision"]) and not ch["cached"]
    assert s.info()["precision"] == ch["precision"] and s.graph.precision == ch["precision"]
    assert ch["probe_ms"] <= 1000 + 3 * max(c["median_ms"] for c in timed) * 2   # budget + at most one round
    assert "rounds" in ch["why"] and "ms" in ch["why"]
    (lane,) = s.info()["size"]["loaded"]
    chosen = next(c for c in ch["candidates"] if c["graph_id"] == s.graph.id)
    assert lane["first_inference_ms"] == chosen["first_ms"]          # the probe's first run was the warm-up
    p = s.run(np.zeros((H, W, 3), np.uint8))
    ref = Session(bundle, backend=ch["backend"], precision=ch["precision"]).run(np.zeros((H, W, 3), np.uint8))
    np.testing.assert_array_equal(p.range_m, ref.range_m)             # the chosen graph is the one that runs
    assert len(list(cache.glob("*.json"))) == 1


def test_second_session_uses_the_cache_and_a_corrupt_cache_is_reprobed(bundle, monkeypatch, cache):
    _cpu(monkeypatch, bf16=True)
    first = Session(bundle, precision="auto").precision_choice
    second = Session(bundle, precision="auto").precision_choice
    assert second.cached and (second.backend, second.precision) == (first.backend, first.precision)
    assert second.probe_ms == 0.0 and second.why.startswith("cached: ")
    (f,) = cache.glob("*.json")
    f.write_text("{not json")
    third = Session(bundle, precision="auto").precision_choice
    assert not third.cached
    f.write_text(json.dumps({"version": P.CACHE_VERSION, "backend": "openvino", "precision": "int8"}))
    assert not Session(bundle, precision="auto").precision_choice.cached   # names a graph the bundle lacks


def test_a_graph_the_backend_refuses_to_compile_is_skipped_with_its_reason(bundle, monkeypatch, cache):
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.errors import BackendUnavailableError

    _cpu(monkeypatch, bf16=True)
    real = Bundle.load_backend

    def refuse_bf16(self, g, name, *a, **k):
        if g.precision == "bf16":
            raise BackendUnavailableError(f"{g.file}: OpenVINO could not compile with inference precision bf16")
        return real(self, g, name, *a, **k)

    monkeypatch.setattr(Bundle, "load_backend", refuse_bf16)
    s = Session(bundle, precision="auto")
    ch = s.precision_choice
    by = {(c.backend, c.precision): c for c in ch.candidates}
    assert by[("openvino", "bf16")].skipped.startswith("could not be loaded here: ")
    assert "could not compile with inference precision bf16" in by[("openvino", "bf16")].skipped
    assert by[("openvino", "bf16")].first_ms is None and "could not be loaded here: openvino bf16" in ch.why
    assert ch.precision == "fp32" and s.run(np.zeros((H, W, 3), np.uint8)).range_m.shape == (H, W)
    def refuse_all(self, g, *a, **k):
        raise BackendUnavailableError(f"{g.file}: refused")

    monkeypatch.setattr(Bundle, "load_backend", refuse_all)
    for f in cache.glob("*.json"):   # the first choice is cached; without it every candidate is probed again
        f.unlink()
    with pytest.raises(BundleError, match=r"precision='auto' could load none of the dex graphs.*refused"):
        Session(bundle, precision="auto", verify=False)


def test_explicit_bf16_is_refused_where_the_cpu_lacks_it(bundle, monkeypatch):
    from dex_edge.runtime.errors import BackendUnavailableError

    _cpu(monkeypatch, bf16=False)
    with pytest.raises(BackendUnavailableError, match=r"dex_fp32\.xml: precision='bf16' runs at OpenVINO inference "
                                                      r"precision bf16, but this CPU has neither AMX.*precision='auto'"):
        Session(bundle, backend="openvino", precision="bf16")
    assert Session(bundle, backend="openvino", precision="fp32").inference_precision == "f32"


def test_precisions_this_cpu_lacks_are_skipped_with_the_reason(bundle, monkeypatch):
    _cpu(monkeypatch, bf16=False)
    ch = Session(bundle, precision="auto", backend="openvino").precision_choice
    skipped = {c.precision: c.skipped for c in ch.candidates if c.skipped}
    assert "neither AMX" in skipped["bf16"] and ch.precision == "fp32" and ch.backend == "openvino"


def test_no_runnable_graph_is_a_bundle_error(tmp_path, monkeypatch):
    _cpu(monkeypatch, bf16=False)
    b = make_bundle(tmp_path / "b", size=(H, W), openvino=True, bf16=True)
    m = json.loads((b / "manifest.json").read_text())
    m["graphs"] = [g for g in m["graphs"] if g["precision"] == "bf16"]
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"precision='auto' found no dex graph that runs natively here.*bf16"):
        Session(b, precision="auto", verify=False)


@pytest.mark.parametrize("int8_ms, expect", [(9.8, "fp32"), (7.0, "int8")])
def test_a_more_accurate_graph_within_five_percent_wins(int8_ms, expect):
    fp32 = P.Candidate("openvino", "fp32", "a", times_ms=[10.0, 10.2, 10.1])
    int8 = P.Candidate("openvino", "int8", "b", times_ms=[int8_ms] * 3)
    best, why = P._pick([int8, fp32], 0.05)
    assert best.precision == expect
    assert ("within 5%" in why) == (expect == "fp32")


def test_int8_without_fast_dot_products_is_skipped():
    from types import SimpleNamespace

    from dex_edge.runtime import profiling

    def find_graph(variant, fmt, precision):
        return SimpleNamespace(id=precision) if precision in ("fp32", "int8") else None

    bundle = SimpleNamespace(manifest=SimpleNamespace(find_graph=find_graph))
    listed = P.candidates(bundle, "dex", ["onnxruntime"], _FakeCpu(profiling.cpu_info(), False, False))
    skipped = {c.precision: c.skipped for c, _ in listed}
    assert skipped["fp32"] is None and skipped["int8"].startswith("no VNNI")


@pytest.mark.parametrize("bf16, int8_fast", [(False, True), (True, False), (True, True)])
def test_int8_bf16_needs_both_bf16_and_fast_int8(bf16, int8_fast):
    """int8-bf16 (the INT8 IR with its unquantised operations at bf16) is a candidate only where both run natively:
    without bf16 the reason names bf16, without VNNI/AMX-INT8 it names the INT8 dot products."""
    from types import SimpleNamespace

    from dex_edge.runtime import profiling

    def find_graph(variant, fmt, precision):
        return SimpleNamespace(id=precision) if precision in ("int8", "int8-bf16") else None

    bundle = SimpleNamespace(manifest=SimpleNamespace(find_graph=find_graph))
    listed = P.candidates(bundle, "dex", ["openvino"], _FakeCpu(profiling.cpu_info(), bf16, int8_fast))
    skipped = {c.precision: c.skipped for c, _ in listed}
    if bf16 and int8_fast:
        assert skipped == {"int8": None, "int8-bf16": None}
    elif not bf16:
        assert skipped["int8"] is None and "avx512_bf16" in skipped["int8-bf16"]
    else:
        assert skipped["int8"].startswith("no VNNI") and skipped["int8-bf16"].startswith("no VNNI")


def test_int8_bf16_is_the_least_accurate_in_the_tie_break():
    """Within 5 % of each other, the INT8 graph with f32 float parts beats the one with bf16 float parts, and every
    precision the manifest knows has a place in the order (the manifest owns the list)."""
    from dex_edge.runtime.manifest import PRECISIONS

    assert P.ACCURACY_ORDER == PRECISIONS and P.ACCURACY_ORDER[-2:] == ("int8", "int8-bf16")
    assert set(P.OV_INFERENCE_PRECISION) == set(PRECISIONS) and P.OV_INFERENCE_PRECISION["int8-bf16"] == "bf16"
    a = P.Candidate("openvino", "int8", "a", times_ms=[10.0] * 3)
    b = P.Candidate("openvino", "int8-bf16", "b", times_ms=[9.7] * 3)
    assert P._pick([b, a], 0.05)[0].precision == "int8"
    b.times_ms = [7.0] * 3
    assert P._pick([b, a], 0.05)[0].precision == "int8-bf16"


class _Clock:
    """A fake ``time.perf_counter`` that only the fake graphs advance: the probe's arithmetic, not this CPU."""

    def __init__(self) -> None:
        self.t = 0.0

    def perf_counter(self) -> float:
        return self.t


def _fake_probe(monkeypatch, cost_s: dict[str, float], budget_s: float = 1.0):
    """choose_precision over OpenVINO graphs whose inference costs ``cost_s[precision]`` seconds of fake time
    (the first one 10 % more, as allocations make it); returns (choice, loaded precisions in load order)."""
    from types import SimpleNamespace

    clock = _Clock()
    monkeypatch.setattr(P, "time", SimpleNamespace(perf_counter=clock.perf_counter))
    _cpu(monkeypatch, bf16=True)
    loads: list[str] = []

    class Graph:
        def __init__(self, precision: str) -> None:
            self.precision, self.runs = precision, 0

        def run(self, feed):
            clock.t += cost_s[self.precision] * (1.1 if self.runs == 0 else 1.0)
            self.runs += 1
            return {}

    def find_graph(variant, fmt, precision):
        return SimpleNamespace(id=precision, precision=precision) if precision in cost_s else None

    def load(g, backend):
        loads.append(g.precision)
        return Graph(g.precision)

    bundle = SimpleNamespace(manifest=SimpleNamespace(find_graph=find_graph, sizes=[(H, W)]), dir=Path("."))
    choice, g, loaded, first = P.choose_precision(bundle, "dex", ["openvino"], 1, load, "image",
                                                  np.zeros((1, 3, H, W), np.float32), budget_s=budget_s,
                                                  use_cache=False)
    assert loaded.precision == g.precision == choice.precision       # the kept backend is the chosen graph's
    assert (first is None) == (choice.probe_ms == 0.0)               # its first outputs, when the probe ran it
    return choice, loads


def test_the_probe_stays_within_its_budget_at_real_size(monkeypatch):
    """UniDepthV2-at-518²-like costs (s per inference; measured: fp32 1.3, bf16 0.71, int8 0.73, int8-bf16 0.53 on
    2 threads of a Zen 4): one round of all four is 3.3 s, so a 1 s probe cannot time them all. It times the
    expected-fastest first, loads nothing it does not time, and stays within the budget."""
    choice, loads = _fake_probe(monkeypatch, {"fp32": 1.3, "bf16": 0.71, "int8": 0.73, "int8-bf16": 0.53})
    assert choice.probe_ms <= 1000.0
    assert loads == ["int8-bf16"]                                    # 0.583 s spent; another predicted 0.583 s
    by = {c.precision: c for c in choice.candidates}
    assert by["int8-bf16"].first_ms == pytest.approx(583.0) and by["int8-bf16"].times_ms == []
    assert all(by[p].not_probed and by[p].load_ms is None for p in ("fp32", "bf16", "int8"))
    assert choice.precision == "int8-bf16" and "not probed (budget spent)" in choice.why
    assert "first inferences only" in choice.why


def test_the_probe_compares_first_inferences_when_no_round_fits(monkeypatch):
    """int8-bf16 (0.33 s first) and int8 (predicted 2 x 0.33 s, took 0.275 s) fit the 1 s budget; fp32
    (predicted 0.66 s) would overrun and is not started; a further round (predicted 0.605 s) does not fit either,
    so the first inferences decide, and the second candidate wins."""
    choice, loads = _fake_probe(monkeypatch, {"fp32": 0.30, "int8": 0.25, "int8-bf16": 0.30})
    assert loads == ["int8-bf16", "int8"] and choice.probe_ms == pytest.approx(605.0)
    assert all(c.times_ms == [] for c in choice.candidates) and choice.precision == "int8"
    assert "openvino fp32" in choice.why.split("not probed")[1]


def test_a_fast_model_gets_interleaved_rounds_and_a_single_graph_no_probe(monkeypatch):
    choice, loads = _fake_probe(monkeypatch, {"fp32": 0.010, "bf16": 0.006, "int8": 0.007})
    rounds = {len(c.times_ms) for c in choice.candidates}
    assert rounds == {P.MAX_ROUNDS} and sorted(loads) == ["bf16", "fp32", "int8"]
    assert choice.precision == "bf16" and choice.probe_ms <= 1000.0
    one, loads = _fake_probe(monkeypatch, {"fp32": 0.5})
    assert loads == ["fp32"] and one.probe_ms == 0.0 and "only dex graph" in one.why
