"""The Maximum-Entropy IRL baseline the seed paper compares against."""
