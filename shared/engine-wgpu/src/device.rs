//! Adapter discovery and device creation. Hardware adapters (discrete, integrated, virtual GPUs)
//! and software ones (Mesa lavapipe on Vulkan, llvmpipe on GL) are told apart by the adapter's
//! device type; the device is requested with the adapter's own limits, so that large storage
//! bindings are available where the hardware has them.

use std::fmt::Write as _;

use crate::GpuError;

/// Which kind of adapter to open.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A hardware GPU (discrete, integrated or virtual).
    Hardware,
    /// A software adapter (lavapipe / llvmpipe).
    Software,
}

/// An opened device with what the backend needs to know about it.
pub(crate) struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub timestamps: bool,
}

fn instance() -> wgpu::Instance {
    // WGPU_BACKEND etc. in the environment narrow the search (e.g. WGPU_BACKEND=gl).
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, driver {} {})",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    )
}

/// One line per adapter wgpu can see: name, backend, device type, driver.
pub fn list_adapters() -> Vec<String> {
    let adapters = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()));
    adapters.iter().map(|a| describe(&a.get_info())).collect()
}

/// Preference of an adapter for `choice` (lower is better), `None` when it is the wrong kind.
fn rank(choice: AdapterChoice, info: &wgpu::AdapterInfo) -> Option<u32> {
    let kind = match (choice, info.device_type) {
        (AdapterChoice::Hardware, wgpu::DeviceType::DiscreteGpu) => 0,
        (AdapterChoice::Hardware, wgpu::DeviceType::IntegratedGpu) => 1,
        (AdapterChoice::Hardware, wgpu::DeviceType::VirtualGpu) => 2,
        (AdapterChoice::Software, wgpu::DeviceType::Cpu) => 0,
        _ => return None,
    };
    Some(kind * 2 + u32::from(info.backend == wgpu::Backend::Gl))
}

/// Picks the best adapter of the wanted kind: hardware prefers discrete over integrated over
/// virtual GPUs; both prefer Vulkan / Metal / DX12 over GL.
fn pick(choice: AdapterChoice) -> Result<wgpu::Adapter, GpuError> {
    // Vulkan / Metal / DX12 first; the GL path (llvmpipe through EGL) only when they give none.
    let inst = instance();
    let mut adapters = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::PRIMARY));
    if !adapters.iter().any(|a| rank(choice, &a.get_info()).is_some()) {
        adapters.extend(pollster::block_on(inst.enumerate_adapters(wgpu::Backends::GL)));
    }
    let mut found = String::new();
    for a in &adapters {
        let _ = write!(found, "{}; ", describe(&a.get_info()));
    }
    let best = adapters
        .into_iter()
        .filter_map(|a| rank(choice, &a.get_info()).map(|r| (r, a)))
        .min_by_key(|(r, _)| *r);
    match best {
        Some((_, a)) => Ok(a),
        None => Err(GpuError::NoAdapter {
            wanted: match choice {
                AdapterChoice::Hardware => "hardware GPU (discrete, integrated or virtual)",
                AdapterChoice::Software => {
                    "software adapter (Mesa lavapipe or llvmpipe: apt-get install mesa-vulkan-drivers libvulkan1)"
                }
            },
            found: if found.is_empty() {
                "no adapter at all".into()
            } else {
                found.trim_end_matches("; ").to_owned()
            },
        }),
    }
}

/// Whether a hardware GPU adapter exists.
pub fn hardware_available() -> bool {
    pick(AdapterChoice::Hardware).is_ok()
}

/// The adapter `open` would take for `choice`, described, or why there is none.
pub fn probe(choice: AdapterChoice) -> Result<String, GpuError> {
    pick(choice).map(|a| describe(&a.get_info()))
}

pub(crate) fn open(choice: AdapterChoice) -> Result<Gpu, GpuError> {
    let adapter = pick(choice)?;
    let info = adapter.get_info();
    let limits = adapter.limits();
    let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
    let features =
        if timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("dejavu"),
        required_features: features,
        required_limits: limits.clone(),
        memory_hints: wgpu::MemoryHints::Performance,
        ..Default::default()
    }))
    .map_err(|e| GpuError::Device { adapter: describe(&info), message: e.to_string() })?;
    // Errors are caught with error scopes around each call; anything else is logged, not a panic.
    device.on_uncaptured_error(std::sync::Arc::new(|e| tracing::error!("wgpu: {e}")));
    let limits = device.limits();
    Ok(Gpu { device, queue, info, limits, timestamps })
}

impl Gpu {
    pub fn describe(&self) -> String {
        describe(&self.info)
    }
}
