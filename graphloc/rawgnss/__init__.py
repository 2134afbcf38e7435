"""Raw GNSS below the fix: frames, corrections, screening, single-epoch WLS, factors and line of sight.

Models only (no file formats, no frontend): the raw-GNSS frontend and the benches compose these.
"""
