"""Drive buses: the interface the bridge runs drives through (base), one module per drive
profile implementing it (epos4, myrio), and the table that names them (profiles)."""
