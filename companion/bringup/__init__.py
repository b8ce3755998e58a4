"""Radio bring-up tools that understand swarm messages: `swarmlink radio listen/scan/record/
calibrate`.

The drivers (radio_drivers) move opaque bytes; these tools decode what they carry, so they live
beside the message (companion.protocol) and the truth pose (companion.truth). `cli.py` is the
command table; `args.py` the key arguments and error-to-exit-code mapping they share.
"""
