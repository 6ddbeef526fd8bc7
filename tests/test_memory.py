"""m23d_infer.memory: the glibc malloc thresholds the Registrar sets once per process."""

import resource
import sys

import numpy as np
import pytest

from m23d_infer import memory

glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt is Linux-only")


@glibc
def test_freed_blocks_are_reused_instead_of_faulted_in_again(monkeypatch):
    monkeypatch.setattr(memory, "_DONE", None)
    for var in memory._ENV:
        monkeypatch.delenv(var, raising=False)
    assert memory.keep_freed_memory() is True
    assert memory.keep_freed_memory() is True  # once per process: the second call only reports
    block = memory.MMAP_THRESHOLD_BYTES // 4  # 4 MiB: above glibc's default mmap threshold of 128 KiB
    a, b = np.ones(block // 8), np.ones(block // 8)  # the heap grows once
    del a, b
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):  # two blocks at a time, as a registration's temporaries come (glibc's defaults: ~20,000 faults)
        a, b = np.ones(block // 8), np.ones(block // 8)  # written: every page touched
        del a, b
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 400, f"{faults} page faults for 40 reused 4 MiB blocks (1,024 pages each)"


def test_disabled_or_set_by_the_environment_leaves_malloc_alone(monkeypatch):
    monkeypatch.setattr(memory, "_DONE", None)
    monkeypatch.setattr(memory, "TUNE_MALLOC", False)
    assert memory.keep_freed_memory() is False
    monkeypatch.setattr(memory, "_DONE", None)
    monkeypatch.setattr(memory, "TUNE_MALLOC", True)
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert memory.keep_freed_memory() is False


def test_registrar_sets_the_thresholds(tiny_model_path, monkeypatch):
    from m23d_infer import Registrar

    calls = []
    monkeypatch.setattr("m23d_infer.registrar.keep_freed_memory", lambda: calls.append(1) or True)
    Registrar(tiny_model_path, num_threads=1)
    assert calls == [1]
