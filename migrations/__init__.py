"""The schema's Alembic scripts, shipped as a package so an installed wheel can migrate
(``services.common.db.alembic_config`` points Alembic here)."""
