"""``capsule-actors serve``: the long-running service (docs/service.md).

- :mod:`.lifecycle`: the service's lifecycle as a pure state machine;
- :mod:`.protocol`: the operator socket's typed requests, replies and events;
- :mod:`.health`: device links with their health and reconnection;
- :mod:`.server`: the operator socket, served on its own thread;
- :mod:`.service`: the process that holds the devices and runs the graphs.
"""
