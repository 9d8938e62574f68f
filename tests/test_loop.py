"""mjxnav.learn.loop: the host loop's schedule, hook order, timing and stopping (no trainer needed)."""

import dataclasses
import os
import signal

import numpy as np
import pytest

from mjxnav.learn import loop


def counting_chunk(state):
    """A stand-in for a compiled chunk: two iterations of metrics per call."""
    state = state + 1
    return state, {"nan": np.zeros(2), "value": np.array([state, state + 0.5])}


def test_schedule_picks_the_evaluated_and_checkpointed_chunks():
    s = loop.Schedule(num_chunks=7, eval_every=3, checkpoint_every=2)
    assert [c for c in range(7) if s.evaluates(c)] == [2, 5]
    assert [c for c in range(7) if s.checkpoints(c)] == [1, 3, 5, 6]
    final = loop.Schedule(num_chunks=6, eval_every=3, final_eval=True)
    assert [c for c in range(6) if final.evaluates(c)] == [2, 5]
    assert not any(loop.Schedule(num_chunks=4).evaluates(c) or loop.Schedule(num_chunks=4).checkpoints(c)
                   for c in range(4))


def test_hooks_run_in_order_with_the_chunk_and_its_evaluation():
    calls = []
    hooks = loop.Hooks(
        check=lambda ch: calls.append(("check", ch.index, int(ch.state))),
        evaluate=lambda ch: calls.append(("evaluate", ch.index)) or {"success": ch.index / 10},
        log=lambda ch, clock: calls.append(("log", ch.index, ch.evaluation, ch.last,
                                            float(ch.metrics["value"].mean()))),
        checkpoint=lambda ch, clock: calls.append(("checkpoint", ch.index)))
    schedule = loop.Schedule(num_chunks=5, first_chunk=2, eval_every=2, final_eval=True,
                             checkpoint_every=10)
    state, clock = loop.run_chunks(counting_chunk, 0, schedule, hooks)
    assert state == 3  # chunks 2, 3, 4: a resumed run starts at first_chunk
    assert calls == [
        ("check", 2, 1), ("log", 2, None, False, 1.25),
        ("check", 3, 2), ("evaluate", 3), ("log", 3, {"success": 0.3}, False, 2.25),
        ("check", 4, 3), ("evaluate", 4), ("log", 4, {"success": 0.4}, True, 3.25),
        ("checkpoint", 4),
    ]
    assert clock.chunks == 3 and clock.steady_chunks == 2 and clock.compile_s is not None
    assert clock.chunk_s == pytest.approx(clock.compile_s + clock.steady_s)
    assert 0 <= clock.eval_s <= clock.elapsed()


def test_a_check_that_raises_stops_the_loop_before_logging():
    logged = []

    def check(chunk):
        if chunk.index == 1:
            raise FloatingPointError("NaN in chunk 1")

    hooks = loop.Hooks(check=check, log=lambda ch, clock: logged.append(ch.index))
    with pytest.raises(FloatingPointError, match="chunk 1"):
        loop.run_chunks(counting_chunk, 0, loop.Schedule(num_chunks=4), hooks)
    assert logged == [0]


def test_a_stop_ends_the_loop_after_a_checkpoint_of_that_chunk():
    calls = []
    hooks = loop.Hooks(log=lambda ch, clock: calls.append(("log", ch.index)),
                       checkpoint=lambda ch, clock: calls.append(("checkpoint", ch.index)),
                       stop=lambda ch: ch.index in (1, 2))
    state, _ = loop.run_chunks(counting_chunk, 0, loop.Schedule(num_chunks=5, checkpoint_every=3), hooks)
    assert state == 2 and calls == [("log", 0), ("log", 1), ("checkpoint", 1)]
    # A stop at a checkpointed chunk writes it once; a stop at the last chunk changes nothing.
    calls.clear()
    loop.run_chunks(counting_chunk, 0, loop.Schedule(num_chunks=5, first_chunk=2, checkpoint_every=3), hooks)
    assert calls == [("log", 2), ("checkpoint", 2)]
    calls.clear()
    hooks = dataclasses.replace(hooks, stop=lambda ch: True)
    loop.run_chunks(counting_chunk, 0, loop.Schedule(num_chunks=5, first_chunk=4, checkpoint_every=3), hooks)
    assert calls == [("log", 4), ("checkpoint", 4)]


def test_sigterm_becomes_a_stop_while_entered():
    before = signal.getsignal(signal.SIGTERM)
    with loop.StopOnSignal() as stop:
        assert not stop(None)
        os.kill(os.getpid(), signal.SIGTERM)  # noted, not fatal
        assert stop(None) and stop.received == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) is before  # a second one would end the process
    assert signal.getsignal(signal.SIGTERM) is before
