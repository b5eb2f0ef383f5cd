"""A task env's close collects at once, or once at the end of ``collection_deferred``."""

from sugar_envs import collection


def test_closes_inside_collection_deferred_collect_once_on_leaving_the_outermost(monkeypatch):
    calls = []
    monkeypatch.setattr(collection.gc, "collect", lambda: calls.append("collected"))
    collection.collect_after_close()
    assert calls == ["collected"]
    calls.clear()
    with collection.collection_deferred():
        collection.collect_after_close()
        with collection.collection_deferred():
            collection.collect_after_close()
        assert calls == []
        collection.collect_after_close()
    assert calls == ["collected"]
    calls.clear()
    with collection.collection_deferred():
        pass
    assert calls == []  # nothing was closed inside
    collection.collect_after_close()
    assert calls == ["collected"]


def test_an_error_inside_still_collects_and_leaves_closes_collecting_again(monkeypatch):
    calls = []
    monkeypatch.setattr(collection.gc, "collect", lambda: calls.append("collected"))
    try:
        with collection.collection_deferred():
            collection.collect_after_close()
            raise RuntimeError("episode failed")
    except RuntimeError:
        pass
    assert calls == ["collected"]
    collection.collect_after_close()
    assert calls == ["collected", "collected"]
