# A real Gen2 over the SDK's RS-485 pass-through (kinova-usb): 250 Hz, the rate public RS-485 drivers hold
# (the SDK starts blocking near 300 Hz). The network's 20 ms step is 5 control periods.
control_period: 0.004    # s
network_period: 0.02     # s, the paper's 20 ms network update
reply_timeout: 0.003     # s, longest wait for the actuators' replies within a 4 ms period
max_missed_cycles: 3     # consecutive cycles ridden through (12 ms) before both arms stop
