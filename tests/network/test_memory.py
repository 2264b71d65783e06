"""The same query gets the same reply, computed once (issue 19, point 2)."""

from __future__ import annotations

import threading
import time

import pytest

from network.memory import AnswerMemory


def test_a_query_sent_again_gets_the_same_bytes_computed_once() -> None:
    memory: AnswerMemory[str] = AnswerMemory()
    calls = []

    def compute() -> tuple[str, bytes]:
        calls.append(1)
        return f"reply {len(calls)}", f"bytes {len(calls)}".encode()

    key = memory.key("rating", "q1", b"payload")
    assert memory.answer(key, compute) == ("reply 1", b"bytes 1")
    assert memory.answer(key, compute) == ("reply 1", b"bytes 1")
    assert memory.answer(memory.key("rating", "q1", b"other payload"), compute) == ("reply 2", b"bytes 2")
    assert len(calls) == 2 and memory.remembered == 1


def test_a_copy_arriving_while_the_first_is_answered_waits_for_that_answer() -> None:
    memory: AnswerMemory[str] = AnswerMemory()
    release, calls, results = threading.Event(), [], []

    def slow() -> tuple[str, bytes]:
        calls.append(1)
        release.wait(5)
        return "once", b"once"

    key = memory.key("comparison", "q", b"p")
    threads = [threading.Thread(target=lambda: results.append(memory.answer(key, slow))) for _ in range(3)]
    for thread in threads:
        thread.start()
    time.sleep(0.2)
    release.set()
    for thread in threads:
        thread.join(5)
    assert calls == [1] and results == [("once", b"once")] * 3


def test_errors_are_not_remembered() -> None:
    memory: AnswerMemory[str] = AnswerMemory()
    key = memory.key("rating", "q", b"p")

    def fail() -> tuple[str, bytes]:
        raise RuntimeError("a worker died")

    with pytest.raises(RuntimeError):
        memory.answer(key, fail)
    assert memory.answer(key, lambda: ("healed", b"ok")) == ("healed", b"ok")


def test_memory_is_bounded_by_bytes_and_age() -> None:
    memory: AnswerMemory[int] = AnswerMemory(max_bytes=100, max_age_s=0.2)
    for i in range(10):
        memory.answer(memory.key("rating", f"q{i}", b""), lambda: (0, bytes(30)))
    assert len(memory) == 3  # 90 of the 100 bytes
    time.sleep(0.3)
    memory.answer(memory.key("rating", "fresh", b""), lambda: (0, b"x"))
    assert len(memory) == 1
