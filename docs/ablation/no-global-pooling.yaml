episodes: 48
workers: 1
network: {pooling_every: 0}   # no global-pooling-bias blocks in the encoder or the heads
