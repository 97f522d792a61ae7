episodes: 48
workers: 1
window_start: 10     # w(i) = 10 from the first iteration (paper: "fixed off-policy window")
