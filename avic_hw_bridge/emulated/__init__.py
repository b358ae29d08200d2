"""Emulated hardware, for tests and `run_hw.sh --emulate`: one module per device (epos4: EPOS4 /
CiA 402 drives, myrio: the myRIO-1900, netft: an ATI Net F/T), the scenario's simulated arm they
all move (arm), and the table of drive emulators by profile (profiles). The real side
(drives/, ft_sources/, bridge, hardware) never imports this package (.importlinter)."""
