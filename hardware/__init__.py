"""hardware: the devices behind one contract each (``hardware.contracts``), the pybullet simulation
(``hardware.sim``) and the rig's adapters (``hardware.real``). Importing this package loads nothing heavy."""
