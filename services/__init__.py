"""sonarmap server: ingest, mapper and api services, their CLI and settings."""
