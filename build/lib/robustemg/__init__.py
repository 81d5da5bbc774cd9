"""robustemg: HD-sEMG gesture decoding that survives electrode dropout.

A tracked reproduction of Tyacke et al., "From Unstable Contacts to Stable
Control: A Deep Learning Paradigm for HD-sEMG in Neurorobotics": a 3D CNN and a
3D Dilated Efficient CapsNet trained on ring-stratified channel-dropout and
electrode-shift augmentation, evaluated under 0-75% electrode dropout.
"""

__version__ = "0.1.0"
