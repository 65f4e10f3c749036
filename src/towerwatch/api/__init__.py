"""The REST API: FastAPI app factory, dependencies, schemas and thin routers."""

from towerwatch.api.app import create_app

__all__ = ["create_app"]
