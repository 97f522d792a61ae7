episodes: 48
workers: 1
# The paper's N×N covariance planes (100×100 on this preset); two ERFNet downsamplers (8 → 16 → 32 channels)
# bring them to 25×25 with the same 32-channel encoder as the spatial network.
network: {encoding: covariance, downsample: 2, channels: 8}
