# A real Gen2 through the base's high-level API (kinova-api): its 100 Hz loop, the paper's configuration.
# Velocity points must come at this rate. The network's 20 ms step is 2 control periods.
control_period: 0.01     # s
network_period: 0.02     # s, the paper's 20 ms network update
reply_timeout: 0.007     # s: (3 + 1) x (10 + 2 x 7) ms = 96 ms, within the 100 ms stop-latency ceiling
max_missed_cycles: 3     # consecutive cycles ridden through (30 ms) before both arms stop
