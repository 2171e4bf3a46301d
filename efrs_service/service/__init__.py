"""The live service: the processing loop, the published message, the HTTP/WebSocket API and the status page."""
