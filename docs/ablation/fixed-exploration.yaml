episodes: 48
workers: 1
c1_start: 4.0        # c1(i) = 4 and δ(i) = 0.3 throughout (paper: "fixed exploration constants")
delta_start: 0.3
