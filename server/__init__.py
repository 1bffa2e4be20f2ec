"""Vantage server side: the offline pipeline (``server.pipeline``) and the Flask app (``server.app``)."""
