"""MuJoCo MJX for any MJCF: model (loading and checking a model), sim (the MJX
environment behind ``gpsjax.core.env.Environment``, with a sensing hook for readings a
system adds to its state), solver_patch (the unrolled constraint solver) and _quiet (MJX
imported without its Warp probe messages). Knows nothing of the Allegro hand, of GPS or
of run directories.
"""
