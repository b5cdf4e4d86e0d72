"""Visual outputs: colour-mapped depth and error pictures, strip images, mp4 video and rerun recordings.

matplotlib, imageio and rerun are optional dependencies, imported only when a function needs them.
"""
