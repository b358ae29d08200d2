# live_view: the graph's topics live in Foxglove (Foxglove WebSocket protocol, foxglove-sdk), and /markers.
live_view:
  ros__parameters:
    scenario: flat             # for the surface profile in /markers
    stop_after_s: 0.0
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    host: "127.0.0.1"          # bind address; any other lets whoever reaches it watch (docs/recording.md "Watching in Foxglove")
    port: 8765                 # 0: a free one (logged)
    publish_hz: 100.0          # per topic, by stamp; 0: every message
    require: ["/joint_states", "/wrench", "/commanded_pose"]   # each matched: /live_view/ready true
