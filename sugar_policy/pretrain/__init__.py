"""SUGAR pre-training. ``read_samples(DIR)`` reads a corpus made by ``sugar-bc scenes`` without a simulator."""

from sugar_envs.scenes.shards import CorpusError, read_corpus_info, read_samples

__all__ = ["CorpusError", "read_corpus_info", "read_samples"]
