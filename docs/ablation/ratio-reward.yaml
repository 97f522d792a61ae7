episodes: 48
workers: 1
network: {reward: ratio, value_scale: 10.0}   # the paper's eq. 5 per step, ΔTr_ROI / (c + c₀), summed
