"""The REST service (FastAPI): `/localize`, `/navigate`, gallery images, health, metrics and a web page.
Depends on `index` and `model`; nothing depends on it."""
