"""The studies' shared executors: results in task order whatever the submission order and the
executor, task seeds independent of everything but the key, errors propagated."""

from __future__ import annotations

import numpy as np
import pytest
from koopfast.studies import executors as ex


def _draw(task: tuple[int, int]) -> float:
    """A task: a number drawn from the task's own seed."""
    root, key = task
    return float(np.random.default_rng(ex.task_seed(root, key, 7)).random())


def _fail(task: int) -> int:
    if task == 2:
        raise ValueError(f"task {task} failed")
    return task


def test_results_are_in_task_order_for_any_order_and_executor():
    tasks = [(3, k) for k in range(6)]
    want = [_draw(t) for t in tasks]
    order = [5, 0, 3, 1, 4, 2]
    assert ex.run_tasks(_draw, tasks) == want
    assert ex.run_tasks(_draw, tasks, order=order) == want
    seen = []
    got = ex.run_tasks(_draw, tasks, workers=2, order=order, on_done=lambda: seen.append(1))
    assert got == want and len(seen) == len(tasks)
    with pytest.raises(ValueError, match="permutation"):
        ex.run_tasks(_draw, tasks, order=[0, 0, 1, 2, 3, 4])


def test_task_seed_depends_on_root_and_key_only():
    a = ex.task_seed(1, 2, 3).generate_state(4)
    np.testing.assert_array_equal(a, np.random.SeedSequence(1, spawn_key=(2, 3)).generate_state(4))
    assert not np.array_equal(a, ex.task_seed(1, 3, 2).generate_state(4))
    assert not np.array_equal(a, ex.task_seed(2, 2, 3).generate_state(4))


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_task_raises_its_error(workers):
    with pytest.raises(ValueError, match="task 2 failed"):
        ex.run_tasks(_fail, list(range(5)), workers=workers)


def test_executor_names():
    assert ex.executor_name(1) == "in-process" and ex.executor_name(3) == "processes"
    assert ex.executor_name(1, client=object()) == "dask"
