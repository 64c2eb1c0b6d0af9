"""Registration of phantom point clouds to the CT mesh: fiducials, ICP, global start, verdict."""
