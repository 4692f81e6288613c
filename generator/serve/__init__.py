"""Serve: what the generator gives its clients.

Seeds to samples to frames (``batches``), the ZeroMQ stream and render server
(``stream``), the REST preview's routers (``preview``) and the viewer (``viewer``, with
``static/``). The HTTP bounds they share with POST /localize are ``protocols.serving``.
"""
