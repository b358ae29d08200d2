"""F/T sources: the interface ft_sensor_driver takes its raw wrench through (base), one module per
backend implementing it (sim, netft), and the table that names them (backends)."""
