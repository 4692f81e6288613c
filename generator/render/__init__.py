"""Render: crops of a prepared scene for any pose.

The camera's footprints and pose sampling (``camera``), what a service renders with
(``context``), the ladder's rungs (``ladder`` their content, ``rungs`` where they live)
and the renderer with its three filters (``renderer``). Uses ``generator.scenes`` only.
"""
