# The default configuration with whole-body compensation off (the baseline of
# docs/tracking.md, "Accuracy in the world"): wmmd bench tracking --config THIS.
base: wmmd.yaml
tasks:
  open_door: {whole_body: false}
  open_door_quick: {whole_body: false}
