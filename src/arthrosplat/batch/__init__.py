"""``arthrosplat batch``: many sequences reconstructed as Ray tasks, one ordinary run folder each.

``manifest`` turns ``INPUTS`` (a folder of sequences or a CSV/JSON manifest) into
:class:`Sequence` rows; ``core`` schedules one Ray task per sequence (``reconstruct``, then
``evaluate`` when a ground truth is known), skips sequences a previous call finished and polls the
run folders' stage records for progress; ``summary`` writes ``ROOT/batch.json``, ``batch.csv`` and
``batch.html``. Design and the cluster recipe: ``docs/batch.md``.
"""

from arthrosplat.batch.manifest import Sequence, load_sequences

__all__ = ["Sequence", "load_sequences"]
