"""The network edge: the WebSocket/HTTP server, fan-out to subscribers, ingest, security, URLs, Prometheus text."""
