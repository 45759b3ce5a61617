# Embedded default: both sides on python-can's in-process virtual bus, classical CAN 1 Mbit/s, 1 kHz.
# For a real adapter change only this block, e.g. interface: socketcan, channel: vcan0 (or can0),
# or interface: pcan, channel: PCAN_USBBUS1. Leave interface/channel out to let python-can take them
# from CAN_INTERFACE / CAN_CHANNEL or can.conf.
bus:
  interface: virtual
  channel: elastic-hil
  bitrate: 1000000        # nominal bit/s
  data_bitrate: 2000000   # CAN FD data phase bit/s (used when fd: true)
  fd: false
  layout: classical       # classical: joints 1-3 on 8-byte frames; fd: joints 1-6 on 64-byte frames
  cycle_hz: 1000
  max_load: 0.70          # a config whose busiest cycle needs more is refused
  receive_all: false      # true: every frame on the bus reaches the node (and the gateway's /can/rx log)
  rx_buffer_bytes: 4194304  # socketcan receive buffer (the kernel default holds ~300 frames, 50 ms here)
