"""The API's version (``/api/v1/health`` and the OpenAPI document): a module of its own, so that the blueprints can
read it without importing the application factory."""

API_VERSION = "1.0.0"
