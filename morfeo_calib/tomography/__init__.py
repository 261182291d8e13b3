"""MMSE tomography, split-tomography filters, LO and Ref reconstructors."""
