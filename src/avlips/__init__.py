"""avlips: photo-realistic lip animation from speech and lip action units.

An implementation of L. Wang and F. K. Soong, "High Quality Lips Animation with Speech and Captured Facial Action
Unit as A/V Input", APSIPA ASC 2012.
"""

__version__ = "0.1.0"
