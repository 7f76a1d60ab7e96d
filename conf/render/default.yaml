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
sparse_points: 20000       # simulated SfM cloud (sparse_pc.ply), like COLMAP's on real data; 0: none
sparse_noise_px: 0.5       # its reprojection error in pixels
sparse_min_views: 2        # depth maps that must see a point for it to be kept
sparse_depth_tolerance: 0.01
