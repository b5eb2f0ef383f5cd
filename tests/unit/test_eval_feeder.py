"""The feeder thread of a parallel evaluation, on a fake pool (no processes, no simulator)."""

import threading
from concurrent.futures import Future

import pytest

from sugar_policy.bc.evaluate import _Feeder, _JobQueue


class CountingPool:
    """Runs each submitted job on a thread after a short delay, recording how many were outstanding."""

    def __init__(self):
        self.outstanding, self.most, self.lock = 0, 0, threading.Lock()

    def submit(self, function, job):
        future = Future()
        with self.lock:
            self.outstanding += 1
            self.most = max(self.most, self.outstanding)

        def finish():
            with self.lock:
                self.outstanding -= 1
            try:
                future.set_result(function(job))
            except RuntimeError as error:
                future.set_exception(error)

        threading.Timer(0.005, finish).start()
        return future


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
    pool, bar = CountingPool(), Bar()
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
    feeder = _Feeder(CountingPool(), queue, 2, Bar())
    feeder.start()
    feeder.join(timeout=30)
    assert isinstance(feeder.error, RuntimeError) and queue.take() is None
