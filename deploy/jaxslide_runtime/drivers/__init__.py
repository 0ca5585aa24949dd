"""Device drivers, each behind an interface of :mod:`jaxslide_runtime.interfaces` and with a
fake at the device's own level: :mod:`.rokubi` (the Bota Rokubi F/T sensor over serial, a fake
on a pseudo-terminal) and :mod:`.qolo_wheels` (Qolo's wheel output through its SPI DAC boards;
recording and datagram buses).
"""
