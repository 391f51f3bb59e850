"""Stage 5: velocity autocorrelation functions, power spectra, damped-oscillation fits,
dispersion, attenuation, Ioffe-Regel limits, and the analysis Dataset."""
