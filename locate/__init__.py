"""Where am I: from a frame's descriptor and pixels to a position in metres with an uncertainty.

The posterior over retrieved gallery items (`posterior`, in a local metric `plane`), geometric
verification against the gallery's own pixels (`verify`, `refine`), and fusing a flight: the grid filter
over the gallery's positions (`grid`, over `states`), the Kalman filter / smoother (`kalman`), recorded
flights (`flight`, `asa-track` in `cli/track`) and live tracks (`live`, the service's `/tracks`).
Depends on `index` and `model`, never on `service`.
"""
