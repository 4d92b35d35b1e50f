"""The hardware path, host side: the Due link's protocol, the emulated Due, the host loop, gains deployment.

Nothing in the simulator's core imports this package (it is the only place
that opens serial ports).  Modules:

* :mod:`.messages`   the message definitions, the one table both sides are built from
* :mod:`.protocol`   frames: ``encode(message)``, ``Decoder``
* :mod:`.gen_header` the firmware's C header, generated from the definitions
"""
