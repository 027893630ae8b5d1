"""The true triaxial test: measurements, the consolidation and shear protocols, specimens, the Thornton benchmark."""
