"""Vehicle identification: K, tau and dead time per axis from flight logs or an excitation flight.

Built on the bridge (the link and the flight) and on sim; the bridge does not import it.
"""
