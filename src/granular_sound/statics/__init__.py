"""Stage 3: static properties from D: elastic moduli and continuum sound speeds v(0), and the
vibrational density of states."""
