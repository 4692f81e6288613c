"""Applications over both sides: what starts, drives and stops processes.

``protocols`` <- ``generator`` and ``protocols`` <- ``trainer`` are libraries that never
import each other; this package assembles them into commands: ``hinted-train`` and
``hinted-eval`` (``train``), the farm launcher ``hinted-farm`` (``farm``), the paper's
experiment ``hinted-experiment`` (``experiment``), spawning and stopping local generator
processes (``processes``), and the console-script entry points that say which extra to
install when one is missing (``entry``). It talks to the generator only through its
command line and the wire, so a trainer-only install runs everything here that does not
start a local generator.
"""
