"""``sonarmap serve``: ingest, mapper and api in one process."""
