"""The hardware path, host side: the Due link's protocol, the emulated Due, the host loop, gains deployment.

Nothing in the simulator's core imports this package (it is the only place
that opens serial ports).  Modules:

* :mod:`.messages`    the message definitions, the one table both sides are built from
* :mod:`.protocol`    frames: ``encode(message)``, ``Decoder``, the message dataclasses
* :mod:`.gen_header`  the firmware's C header, generated from the definitions
* :mod:`.models`      the simulator's stages as each end of the link calls them (``World``)
* :mod:`.link`        opening a port safely (never 1200 baud; ``auto`` finds the Due), ``Link``
* :mod:`.virtual_due` the emulated Due (``jaxauv virtual-due``)
* :mod:`.host`        the 10 Hz host loop (``jaxauv hil``)
* :mod:`.deploy`      validating, uploading and saving gains (``jaxauv deploy``)
* :mod:`.cli`         the three subcommands, registered into ``jaxauv``'s parser
"""
