"""The feeder thread of a parallel evaluation, on a fake pool (no processes, no simulator)."""

import threading
from concurrent.futures import Future

import pytest

from sugar_policy.bc.evaluate import _Feeder, _JobQueue


class GatedPool:
    """Finishes a job (the oldest, on a timer thread) only after ``limit`` are outstanding, and every job once
    ``total`` were submitted. A feeder that keeps ``limit`` in flight then waits, so the most outstanding at once is
    ``limit`` however slow the machine; one that submits fewer never sees a job finish, and one that submits more
    gets past ``limit`` before the timer fires."""

    def __init__(self, limit: int, total: int):
        self.limit, self.total = limit, total
        self.outstanding: list = []
        self.submitted, self.most, self.lock = 0, 0, threading.Lock()

    def submit(self, function, job):
        future = Future()
        with self.lock:
            self.outstanding.append((future, function, job))
            self.submitted += 1
            self.most = max(self.most, len(self.outstanding))
            every = self.submitted == self.total
            if every or len(self.outstanding) >= self.limit:
                threading.Timer(0.02, self._finish, args=(every,)).start()
        return future

    def _finish(self, every: bool):
        with self.lock:
            count = len(self.outstanding) if every else 1
            ready, self.outstanding = self.outstanding[:count], self.outstanding[count:]
        for future, function, job in ready:
            try:
                future.set_result(function(job))
            except RuntimeError as error:
                future.set_exception(error)


class Bar:
    def __init__(self):
        self.n = 0

    def update(self, count):
        self.n += count


@pytest.mark.parametrize("in_flight", [1, 2, 4])
def test_the_feeder_keeps_its_share_of_episodes_in_flight_and_returns_every_result(monkeypatch, in_flight):
    from sugar_policy.bc import evaluate

    monkeypatch.setattr(evaluate, "_keyed_episode_job", lambda job: (job[:2], {"seed": job[1]}))
    jobs = [("A", seed, 0, False, None) for seed in range(12)]
    pool, bar = GatedPool(in_flight, len(jobs)), Bar()
    feeder = _Feeder(pool, _JobQueue(jobs), in_flight, bar)
    feeder.start()
    feeder.join(timeout=30)
    assert feeder.error is None and bar.n == 12
    assert sorted(key for key, _ in feeder.results) == [("A", seed) for seed in range(12)]
    assert pool.most == in_flight


def test_the_feeder_stops_handing_out_episodes_after_an_error(monkeypatch):
    from sugar_policy.bc import evaluate

    def job_that_fails(job):
        raise RuntimeError(f"episode {job[1]} failed")

    monkeypatch.setattr(evaluate, "_keyed_episode_job", job_that_fails)
    queue = _JobQueue([("A", seed, 0, False, None) for seed in range(10)])
    feeder = _Feeder(GatedPool(2, 10), queue, 2, Bar())
    feeder.start()
    feeder.join(timeout=30)
    assert isinstance(feeder.error, RuntimeError) and queue.take() is None
