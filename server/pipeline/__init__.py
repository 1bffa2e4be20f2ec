"""The offline recommender, usable without the web server: one module per step (as hloc does)."""
