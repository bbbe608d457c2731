"""Model statistics (compactness, generalization, specificity), fit error measures, figures."""
