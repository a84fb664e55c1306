control_period: 0.001    # s, the paper's 1 ms
network_period: 0.02     # s, the paper's 20 ms network update
reply_timeout: 0.005     # s, longest wait for a joint's reply
max_missed_cycles: 3     # consecutive cycles ridden through before both arms stop
