"""Attribute names under which HDF5 and zarr writers (the project's simulations first) keep
acquisition settings, and the factor from each to the config's unit."""

__all__ = ["ATTR_ALIASES", "TEXT_ATTRS"]

# name → (key in the config's terms, factor from the attribute's unit to the key's)
ATTR_ALIASES: dict[str, tuple[str, float]] = {
    "energy_eV": ("energy_eV", 1.0),
    "beam_energy_eV": ("energy_eV", 1.0),
    "accelerating_voltage_V": ("energy_eV", 1.0),
    "voltage_V": ("energy_eV", 1.0),
    "energy_keV": ("energy_eV", 1e3),
    "beam_energy_keV": ("energy_eV", 1e3),
    "accelerating_voltage_kV": ("energy_eV", 1e3),
    "semiangle_mrad": ("semiangle_mrad", 1.0),
    "convergence_semiangle_mrad": ("semiangle_mrad", 1.0),
    "semi_angle_mrad": ("semiangle_mrad", 1.0),
    "probe_semiangle_mrad": ("semiangle_mrad", 1.0),
    "scan_step_A": ("scan_step_A", 1.0),
    "step_size_A": ("scan_step_A", 1.0),
    "scan_step_nm": ("scan_step_A", 10.0),
    "detector_pixel_size_mrad": ("detector_pixel_mrad", 1.0),
    "detector_pixel_mrad": ("detector_pixel_mrad", 1.0),
    "detector_pixel_size_invA": ("detector_pixel_invA", 1.0),
    "detector_pixel_invA": ("detector_pixel_invA", 1.0),
    "defocus_A": ("defocus_A", 1.0),
    "defocus_nm": ("defocus_A", 10.0),
    "camera_length_mm": ("camera_length_mm", 1.0),
    "camera_length_m": ("camera_length_mm", 1e3),
    "realspace_pixel_size_A": ("real_space_pixel_A", 1.0),
}
TEXT_ATTRS = {"detector": "detector", "detector_name": "detector", "instrument": "instrument"}
