# the paper's back-projection along whole rays and running average over frames
name: mean
sampling: nearest   # nearest (as the release) or bilinear
