"""training.allocator: freed memory kept for reuse (glibc), the opt-out, and the fast path applying it."""

import platform
import resource

import pytest
import torch

import training.allocator as allocator
import training.gather_contract as gather_contract_module

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
BLOCK = 16 << 20  # floats: 64 MB, above glibc's largest mmap threshold (32 MB)


def _faults_per_cycle(cycles: int) -> list[int]:
    """Minor page faults taken by each of ``cycles`` rounds of allocating, filling and freeing
    a 64 MB tensor."""
    out = []
    for _ in range(cycles):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        torch.empty(BLOCK).fill_(1.0)
        out.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return out


@pytest.fixture()
def restore_allocator():
    yield
    allocator.default_allocation()


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_retained_memory_is_reused_without_page_faults(restore_allocator):
    pages = BLOCK * 4 // resource.getpagesize()
    assert allocator.default_allocation()
    assert min(_faults_per_cycle(4)) > pages // 2  # mmapped afresh each time, a page at a time
    assert allocator.retain_freed_memory()
    # from the heap: once glibc's free lists hold a block that fits (the first few rounds grow
    # the heap: torch asks for 64-byte-aligned blocks, which a freed block of the same size
    # cannot always hold), rounds reuse it without faulting
    assert min(_faults_per_cycle(16)[-4:]) < pages // 20


def test_other_c_libraries_are_left_alone(monkeypatch):
    monkeypatch.setattr(allocator.platform, "libc_ver", lambda: ("", ""))
    assert allocator.retain_freed_memory() is False
    assert allocator.default_allocation() is False


@pytest.mark.parametrize(("env", "applied"), [(None, True), ("1", True), ("0", False), (" 0 ", False)])
def test_retain_once_applies_once_unless_opted_out(monkeypatch, env, applied):
    calls = []
    monkeypatch.setattr(allocator, "_APPLIED", False)
    monkeypatch.setattr(allocator, "retain_freed_memory", lambda: calls.append(1) or True)
    if env is None:
        monkeypatch.delenv("RPR_RETAIN_HEAP", raising=False)
    else:
        monkeypatch.setenv("RPR_RETAIN_HEAP", env)
    allocator.retain_once()
    allocator.retain_once()
    assert len(calls) == (1 if applied else 0)


def test_the_training_fast_path_retains_freed_memory(monkeypatch):
    calls = []
    monkeypatch.setattr(gather_contract_module, "retain_once", lambda: calls.append(1))
    z = torch.randn(1, 2, 4, 3)
    gather_contract_module.gather_contract(z, torch.randn(1, 5, 2), torch.zeros(1, 2, 4, dtype=torch.int64))
    assert calls == [1]
