"""horizonstream: the HorizonStream streaming 3D reconstruction model.

The model (presets, streaming session, checkpoint loading, outputs, evaluation) is built
from the ops of `horizonstream_kernels`; it is not part of this release yet, so this
package only reserves the name and exposes nothing.
"""
__all__: list[str] = []
