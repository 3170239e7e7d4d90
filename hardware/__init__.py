"""hardware: the devices behind one contract each (``hardware.contracts``, with the :class:`~hardware.contracts.Device`
base every device connects by), the trial's scenario every backend is set up from (``hardware.scenario``), the
pybullet simulation (``hardware.sim``) and the rig's adapters (``hardware.real``). Importing this package loads
nothing heavy."""
