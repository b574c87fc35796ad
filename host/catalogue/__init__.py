"""The trait catalogue: every processed run's traits, per plant over time, in one database.

SQLite by default (``catalogue.sqlite`` beside the runs), PostgreSQL with ``postgresql://...``; one schema
for both, grown by numbered migrations (``host.catalogue.migrations``). Modules: db (connections and the
two dialects), migrations (the schema and its versions), store (the Catalogue: runs and trait rows,
idempotent), rows (a ``host process`` summary -> trait rows), plot (growth / CWSI over time per plant),
cli (``python -m host traits``).
"""

from __future__ import annotations

from host.catalogue.rows import TraitRow, rows_from_summary
from host.catalogue.store import Catalogue, default_db_url, open_catalogue

__all__ = ["Catalogue", "TraitRow", "default_db_url", "open_catalogue", "rows_from_summary"]
