# Ray-cast renderer of the synthetic scenes.
defaults:
  - render_schema

supersample: 2           # rays per pixel side for RGB (masks/ids/depth: pixel centre)
shadows: true
sun_azimuth_deg: 35.0
sun_elevation_deg: 55.0
ambient: 0.35
diffuse: 0.75
min_visible_pixels: 4    # a fruit is "seen" in a view with at least this many pixels
contact_sheet_views: 4
