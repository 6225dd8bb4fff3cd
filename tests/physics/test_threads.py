import multiprocessing
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from physics.threads import Balance, ThreadTeam, balanced_sizes


def finish_times(sizes, starts, per_item):
    return np.asarray(starts) + np.asarray(per_item) * np.asarray(sizes)


def test_equal_threads_get_equal_chunks():
    assert balanced_sizes(500, [0.0, 0.0], [1e-6, 1e-6]) == [250, 250]
    assert balanced_sizes(7, [0.0] * 3, [1.0] * 3) in ([3, 2, 2], [2, 3, 2], [2, 2, 3])


def test_a_late_starting_thread_gets_fewer_items_so_both_end_together():
    # the worker starts 40 us late and both take 1.1 us per world: it takes about 18 worlds fewer
    sizes = balanced_sizes(500, [0.0, 40e-6], [1.1e-6, 1.1e-6])
    assert sizes == [268, 232]
    ends = finish_times(sizes, [0.0, 40e-6], [1.1e-6, 1.1e-6])
    assert abs(ends[0] - ends[1]) <= 1.1e-6


def test_a_thread_that_would_start_after_the_others_end_keeps_one_item():
    assert balanced_sizes(10, [0.0, 1.0], [1e-3, 1e-3]) == [9, 1]


@settings(max_examples=200, deadline=None)
@given(
    st.integers(3, 2000),
    st.lists(st.tuples(st.floats(0.0, 1e-4), st.floats(1e-7, 1e-5)), min_size=1, max_size=3),
)
def test_balanced_sizes_cover_the_items_and_end_within_one_item_of_each_other(total, chunks):
    starts, per_item = zip(*chunks, strict=True)
    if total < len(chunks):
        return
    sizes = balanced_sizes(total, starts, per_item)
    assert sum(sizes) == total and all(n >= 1 for n in sizes)
    ends = finish_times(sizes, starts, per_item)
    loaded = [i for i, n in enumerate(sizes) if n > 1]  # a chunk cut back to one item starts too late to matter
    if loaded:
        assert max(ends[loaded]) - min(ends[loaded]) <= max(per_item) + 1e-12


def test_balanced_sizes_reject_bad_input():
    with pytest.raises(ValueError, match="total"):
        balanced_sizes(1, [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="per_item"):
        balanced_sizes(10, [0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="per_item"):
        balanced_sizes(10, [0.0, float("nan")], [1.0, 1.0])


def test_balance_proposes_the_sizes_that_measured_times_call_for_and_then_holds():
    balance = Balance(2, period=4)
    sizes = [250, 250]
    for _ in range(4):  # the worker starts 40 us late, 1.1 us per world on both threads
        balance.observe(sizes, [0.0, 40e-6], [250 * 1.1e-6, 40e-6 + 250 * 1.1e-6])
    proposal = balance.propose(sizes)
    assert proposal == [268, 232]
    for _ in range(4):
        balance.observe(proposal, [0.0, 40e-6], [268 * 1.1e-6, 40e-6 + 232 * 1.1e-6])
    assert balance.propose(proposal) is None  # balanced: within the dead band


def test_balance_proposes_only_once_per_period():
    balance = Balance(2, period=4)
    balance.observe([250, 250], [0.0, 40e-6], [275e-6, 315e-6])
    assert balance.propose([250, 250]) is None


@pytest.mark.parametrize("threads", [1, 2, 3, 7])
def test_a_team_runs_one_task_per_thread_and_reports_when_each_ran(threads):
    team = ThreadTeam(threads)
    seen = [None] * threads

    def task(i):
        def run():
            seen[i] = threading.get_ident()

        return run

    for _ in range(3):  # the workers wake each other as a tree, every call
        seen[:] = [None] * threads
        starts, ends = team.run([task(i) for i in range(threads)])
        assert seen[0] == threading.get_ident() and len(set(seen)) == threads
        assert all(0 <= s <= e for s, e in zip(starts, ends, strict=True))
    workers = [worker.thread for worker in team._workers]
    team.close()
    team.close()  # idempotent
    for thread in workers:
        thread.join(5)
    assert not any(thread.is_alive() for thread in workers)
    team.run([task(0)])  # closed: the one task on the caller's thread


def test_a_worker_error_reaches_the_caller_after_every_task_has_finished():
    team = ThreadTeam(2)
    done = []

    def fail():
        raise RuntimeError("kernel failed")

    with pytest.raises(RuntimeError, match="kernel failed"):
        team.run([lambda: done.append(0), fail])
    assert done == [0]
    team.run([lambda: done.append(1), lambda: done.append(2)])  # the team still works
    assert sorted(done) == [0, 1, 2]
    team.close()


def test_a_team_rejects_bad_arguments():
    with pytest.raises(ValueError, match="threads"):
        ThreadTeam(0)
    team = ThreadTeam(2)
    with pytest.raises(ValueError, match="tasks"):
        team.run([lambda: None])
    team.close()


def _run_in_child(team, queue):
    done = []
    team.run([lambda: done.append(0), lambda: done.append(1)])
    queue.put(sorted(done))


def test_a_forked_child_runs_the_team_on_threads_of_its_own():
    team = ThreadTeam(2)
    team.run([lambda: None, lambda: None])
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_run_in_child, args=(team, queue))
    child.start()
    child.join(20)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0  # not stuck waiting for workers that were not forked with it
    assert queue.get(timeout=5) == [0, 1]
    team.close()
