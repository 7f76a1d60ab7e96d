# Ray-cast renderer of the synthetic scenes.
# Every key and its default: RenderParams (fruitsplat/synth/config.py); this file lists only what differs.
defaults:
  - render_schema
