"""Each device's wire protocol, both ends: codecs, framing and command serving.

Drivers (:mod:`acq_clients.devices`) decode what a device sends; simulators
(:mod:`replay`) and device-side programs (the Tekscan bridge) speak the same
protocol from the device's side. Both import it from here, so a protocol is
written once.
"""
