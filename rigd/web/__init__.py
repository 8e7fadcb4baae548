"""The operator's view: a local web page, Prometheus ``/metrics`` (the ``[web]`` service).

It reaches the rig only through :class:`rigd.services.Host` and imports nothing of the rig
beyond the core modules and that seam. Modules: :mod:`.service` (settings, the HTTP server
and its connection guard), :mod:`.metrics` (fed from the event bus and ``status``),
:mod:`.auth` (password hashes, sessions), :mod:`.live` (the websocket pushing state,
status and camera view to the pages), :mod:`.view` (the camera frame with the vision's
overlay, drawn and JPEG-encoded on a thread of its own), :mod:`.plots` (inline SVG),
:mod:`.page` (the HTML).
"""
