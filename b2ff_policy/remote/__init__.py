"""Remote policies: ``b2ff serve`` (server), ``remote`` (client of it), ``openpi`` (client of any openpi server).

wire     the frames: openpi's msgpack_numpy, the protocol's values, checks (``SCHEMA.md``)
server   ``b2ff serve``: any policy spec over a websocket, one episode state per connection
client   ``--policy remote,uri=ws://host:port``: a ForesightPolicy by calls (retries, timeouts)
openpi   ``--policy openpi,uri=ws://host:port``: an actions-only openpi VLA (no-fix, no bank)
"""
