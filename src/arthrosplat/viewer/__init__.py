"""The browser viewer (viser): splats, camera path, the input frame with the AR overlay, and
the measurement / annotation tools. Reads a finished run; binds 127.0.0.1 unless asked.
"""
