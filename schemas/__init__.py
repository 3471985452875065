"""The protocol's JSON Schemas, one per message, installed with motiond as package data
(``importlib.resources.files("schemas")``); ``daemon/schemas.py`` loads them."""
