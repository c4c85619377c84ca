"""Alembic revisions of the store, one chain (a package so that an installed mvboot ships them)."""
