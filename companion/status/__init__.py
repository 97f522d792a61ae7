"""The operator's status page: a read-only web page and JSON API served by the companion while it runs.

- :mod:`.address`: the ``status.listen`` address and the token file (checked at start, before take-off).
- :mod:`.snapshot`: what the MAVLink loop publishes, twice a second: references to immutable state and a few
  numbers, never a rendering (the loop pass stays as fast as without a page).
- :mod:`.render`: the ``/api/state`` JSON and the ``/api/map.png`` picture, made once per snapshot by the
  server's publisher thread (the PNG once per map).
- :mod:`.server`: binds the address, starts the server process and feeds it each snapshot's bytes.
- :mod:`.child`: the server process (standard library only, ``python -I -S``): ``/``, ``/api/state``,
  ``/api/map.png``, ``/api/events`` (server-sent events), behind a token on any non-loopback address; it ends
  with the companion.
"""
