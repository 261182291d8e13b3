"""WFS pupil-image registration: fit from subaperture flux maps, product, application."""
