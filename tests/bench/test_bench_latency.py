"""bench.bench_latency: each child's own wall, CPU and peak memory, and the targets read from them."""

import sys

from bench.bench_latency import TARGETS, _timed, import_cpu, loaded_kernels, targets


def test_each_child_reports_its_own_peak_memory_not_the_largest_so_far():
    big = _timed([sys.executable, "-c", "b = bytearray(300 << 20); b[::4096] = b'x' * len(b[::4096]); print(1)"], {})
    small = _timed([sys.executable, "-c", "print(2)"], {})
    assert big["stdout"].strip() == "1" and small["stdout"].strip() == "2"
    assert big["peak_rss_mb"] > 300 > small["peak_rss_mb"]
    assert big["cpu_s"] >= 0 and big["wall_s"] > 0


def test_targets_frames_per_second_at_least_the_rest_at_most():
    res = dict.fromkeys(TARGETS, 0.0)
    res.update(one_frame_wall_s=1.2, one_frame_peak_rss_mb=380.0, sequence_frames_per_s=16.0)
    t = targets(res)
    assert list(t) == list(TARGETS)
    assert not t["one_frame_wall_s"]["met"] and t["one_frame_peak_rss_mb"]["met"]
    assert t["sequence_frames_per_s"]["met"] and t["load_s"]["met"]
    res["sequence_frames_per_s"] = 14.9
    assert not targets(res)["sequence_frames_per_s"]["met"]


def test_loaded_kernels_lists_a_dispatcher_once_it_holds_a_signature():
    import types

    from numba import njit

    mod = types.ModuleType("models.fake._probe_kernels")
    mod.add_one = njit(lambda x: x + 1)
    mod.not_a_kernel = len
    assert loaded_kernels([mod]) == []
    assert mod.add_one(1) == 2
    assert loaded_kernels([mod]) == ["models.fake._probe_kernels.add_one"]


def test_import_cpu_is_per_module_over_a_bare_interpreter():
    res = import_cpu({}, modules=("json", "numpy"), runs=1)
    assert list(res) == ["baseline", "json", "numpy"]
    assert res["baseline"] > 0
    assert res["numpy"] > res["json"]
