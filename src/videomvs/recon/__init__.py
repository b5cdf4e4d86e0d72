"""3D reconstruction: TSDF fusion of depth maps, mesh metrics and headless mesh previews.

Open3D is an optional dependency (``pip install "videomvs[recon]"``); it is imported only when a function
needs it. Importing this package is cheap.
"""
