"""ODT and CVT energies (``000_6d9cd82716772d5f.txt``; ``002_37b963742fc69a97.txt`` §3)."""
