# A real Gen2 through the base's high-level API (kinova-api): its 100 Hz loop, the paper's configuration.
# Velocity points must come at this rate: the base applies one every 10 ms tick, so a slower loop leaves ticks
# without a point and the arm short of its speed (kinova-ros README). The network's 20 ms step is 2 control periods.
# Each SDK call blocks about 2.8 ms over USB (kinova-ros #281, #372), so a 10 ms cycle affords 3 calls: the
# position, one more getter in turn (velocity, torque; the gravity-free torque too without a host gravity model) and
# the velocity point. kinova-api reads that many by default at this period (api_arm.default_calls_per_cycle: 2
# getters). Under the fake SDK's Gen2 timing (python benchmarks/bench_sdk.py --timing) that is 8.4 ms of USB a cycle
# (p99 12 ms), and every command holds 10 ms (tests/test_sdk_e2e.py, docs/hardware.md); every getter every cycle
# takes 11.1-13.9 ms and cannot.
control_period: 0.01     # s
network_period: 0.02     # s, the paper's 20 ms network update
reply_timeout: 0.007     # s: (3 + 1) x (10 + 2 x 7) ms = 96 ms, within the 100 ms stop-latency ceiling
max_missed_cycles: 3     # consecutive cycles ridden through (30 ms) before both arms stop
