# Random views on the upper hemisphere around the crown (the paper's synthetic data).
defaults:
  - cameras_schema

n_views: 100
placement: hemisphere
resolution: 256        # width in pixels
aspect: 1.0            # width / height
focal_mm: 35.0
sensor_mm: 36.0
distance: 0.0          # metres from the crown centre; 0 frames the crown (fill)
fill: 0.8
min_elevation_deg: 5.0
max_elevation_deg: 60.0
seed: 0
