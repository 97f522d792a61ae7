episodes: 48
workers: 1
forced_playouts: false   # no forced playouts, no policy-target pruning
