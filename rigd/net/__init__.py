"""The station in a charging network: OCPP 2.0.1 to a central system (:mod:`rigd.net.ocpp`)
and MQTT telemetry (:mod:`rigd.net.mqtt`), each a :class:`rigd.services.Service`.

This package imports only rigd's core (errors, settings, journal) and the services seam; it
reaches the rig through :class:`rigd.services.Host` alone.
"""
