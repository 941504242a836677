# The default configuration with whole-body compensation off (the baseline of
# docs/tracking.md, "Accuracy in the world"): wmmd bench tracking --config THIS.
base: wmmd.yaml
tasks:
  open_door: {kind: open_door, file: config/tasks/open_door.yaml, whole_body: false}
  open_door_quick: {kind: open_door, file: config/tasks/open_door.yaml, speed: 1.5,
                    whole_body: false}
