"""The operator's status page: a read-only web page and JSON API served by the companion while it runs.

- :mod:`.address`: the ``status.listen`` address and the token file (checked at start, before take-off).
- :mod:`.snapshot`: what the MAVLink loop publishes, twice a second: references to immutable state and a few
  numbers, never a rendering (the loop pass stays as fast as without a page).
- :mod:`.render`: the ``/api/state`` JSON and the ``/api/map.png`` picture, made in the server's threads.
- :mod:`.server`: the HTTP server (standard library, its own daemon threads): ``/``, ``/api/state``,
  ``/api/map.png``, ``/api/events`` (server-sent events), behind a token on any non-loopback address.
"""
