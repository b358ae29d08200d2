# ft_sensor_driver: raw F/T samples -> /wrench (tare, tool gravity compensation, saturation/dropout checks, base frame, low-pass).
ft_sensor_driver:
  ros__parameters:
    use_sim_time: true
    scenario: flat             # the sensor section gives cutoff_hz, rated_force_N and gravity_compensation; robot.tool the tool
    stop_after_s: 0.0
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    backend: sim               # sim: /ft_sensor/raw from plant_sim
    tare_samples: 50
