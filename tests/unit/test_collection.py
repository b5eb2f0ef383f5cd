"""A task env's close collects at once, or once at the end of ``collection_deferred``."""

from sugar_envs import collection


def fake_close(calls: list) -> None:
    """What ``SugarTaskEnv.close`` does after ManiSkill's close."""
    if collection.close_collects():
        calls.append("close collected")
    else:
        collection.skipped_collection()


def test_closes_inside_collection_deferred_collect_once_on_leaving_the_outermost(monkeypatch):
    calls = []
    monkeypatch.setattr(collection.gc, "collect", lambda: calls.append("deferred collection"))
    fake_close(calls)
    assert calls == ["close collected"]
    calls.clear()
    with collection.collection_deferred():
        fake_close(calls)
        with collection.collection_deferred():
            fake_close(calls)
        assert calls == []
        fake_close(calls)
    assert calls == ["deferred collection"]
    calls.clear()
    with collection.collection_deferred():
        pass
    assert calls == []  # nothing was closed inside
    fake_close(calls)
    assert calls == ["close collected"]


def test_an_error_inside_still_collects_and_leaves_closes_collecting_again(monkeypatch):
    calls = []
    monkeypatch.setattr(collection.gc, "collect", lambda: calls.append("deferred collection"))
    try:
        with collection.collection_deferred():
            fake_close(calls)
            raise RuntimeError("episode failed")
    except RuntimeError:
        pass
    assert calls == ["deferred collection"] and collection.close_collects()
