//! The network, run by ONNX Runtime through `ort`: one intra-op thread, no spinning, the session
//! built once, input and output tensors allocated once and reused (no Rust allocation per step;
//! ONNX Runtime's C++ core still uses its own allocator inside `Run`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::AsPointer;
use ort::environment::Environment;
use ort::memory::Allocator;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{HasSelectedOutputs, IoBinding, OutputSelector, RunOptions, Session};
use ort::value::{Tensor, ValueType};

use crate::config::Config;
use crate::policy::contract::{
    ACTIONS_NAME, ContractError, EST_VEL_NAME, INPUT_NAME, METADATA_KEY, ModelShapes,
    PolicyContract,
};
use crate::policy::{InferError, PolicyEngine};

/// The library path `build.rs` provisioned (empty if it could not).
const BUILT_IN_DYLIB: &str = env!("HIMHA_ORT_DYLIB");
const ORT_VERSION: &str = env!("HIMHA_ORT_VERSION");

/// A policy that could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum PolicyLoadError {
    #[error(
        "ONNX Runtime is not available: {0}\n  himha needs libonnxruntime.so {ORT_VERSION}. The build \
         fetches it with `python3 -m pip download onnxruntime=={ORT_VERSION}` (needs python3, pip and \
         access to PyPI). On an offline machine: copy the wheel over, unzip it, and set \
         ORT_DYLIB_PATH=/path/to/onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}"
    )]
    Runtime(String),
    #[error("model {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error(transparent)]
    Contract(#[from] ContractError),
}

static ENVIRONMENT: OnceLock<Result<Environment, String>> = OnceLock::new();

/// Where the ONNX Runtime library comes from: `ORT_DYLIB_PATH`, else what the build fetched.
pub fn runtime_library() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    (!BUILT_IN_DYLIB.is_empty()).then(|| PathBuf::from(BUILT_IN_DYLIB))
}

/// The process's one ONNX Runtime environment (ort allows a single one per process).
pub fn environment() -> Result<&'static Environment, PolicyLoadError> {
    ENVIRONMENT
        .get_or_init(|| {
            let lib = runtime_library().ok_or_else(|| {
                "the build could not fetch it and ORT_DYLIB_PATH is not set".to_string()
            })?;
            if !lib.exists() {
                return Err(format!("{} does not exist", lib.display()));
            }
            // Nothing else from ort may run before this succeeds: it would panic instead.
            ort::init_from(&lib)
                .map_err(|e| format!("{}: {e}", lib.display()))?
                .with_name("himha")
                .with_telemetry(false)
                .build()
                .map_err(|e| format!("{}: {e}", lib.display()))
        })
        .as_ref()
        .map_err(|e| PolicyLoadError::Runtime(e.clone()))
}

/// ONNX Runtime's session options that may change the step's speed (one intra-op thread, no
/// spinning, always). `Default` is what the service uses; `benches/policy.rs` measures each
/// (measured on the 2-core VM, p50 of a hot step: optimisation level 3 and the memory pattern
/// each save about 1.4 µs, IoBinding about 0.5 µs, the arena nothing measurable; all kept).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionSettings {
    /// Graph optimisation level: 0 = none, 1 = basic, 2 = extended, 3 = all.
    pub optimization_level: u8,
    /// Plan the intermediate buffers once from the first runs' shapes.
    pub memory_pattern: bool,
    /// The CPU arena allocator (else plain malloc per intermediate buffer).
    pub cpu_arena: bool,
    /// Input and outputs bound once (IoBinding, run with `RunWithBinding`) instead of passed
    /// by name on every run (preallocated outputs).
    pub io_binding: bool,
}

impl Default for SessionSettings {
    fn default() -> Self {
        SessionSettings {
            optimization_level: 3,
            memory_pattern: true,
            cpu_arena: true,
            io_binding: true,
        }
    }
}

/// How the network's input and outputs reach `Run`.
enum Io {
    /// Input by name, outputs preallocated in the run options.
    Named(RunOptions<HasSelectedOutputs>),
    /// Bound once; the outputs are written into these tensors.
    Bound {
        binding: Box<IoBinding>,
        actions: Tensor<f32>,
        est_vel: Tensor<f32>,
    },
}

/// A loaded network and its reconciled contract.
pub struct OnnxPolicy {
    session: Session,
    input: Tensor<f32>,
    io: Io,
    input_len: usize,
}

fn build_session(
    env: &Environment,
    model: &Path,
    settings: &SessionSettings,
) -> ort::Result<Session> {
    let level = match settings.optimization_level {
        0 => GraphOptimizationLevel::Disable,
        1 => GraphOptimizationLevel::Level1,
        2 => GraphOptimizationLevel::Level2,
        _ => GraphOptimizationLevel::Level3,
    };
    Session::builder(env)?
        .with_optimization_level(level)?
        .with_memory_pattern(settings.memory_pattern)?
        .with_execution_providers([ort::ep::CPU::default()
            .with_arena_allocator(settings.cpu_arena)
            .build()])?
        .with_intra_threads(1)?
        .with_inter_threads(1)?
        .with_parallel_execution(false)?
        .with_intra_op_spinning(false)?
        .with_inter_op_spinning(false)?
        .commit_from_file(model)
}

/// The length of a `[1, n]` or `[n]` float tensor (batch dimension 1 or dynamic).
fn flat_len(t: &ValueType) -> Option<usize> {
    let ValueType::Tensor { shape, .. } = t else {
        return None;
    };
    match shape[..] {
        [n] if n > 0 => Some(n as usize),
        [b, n] if (b == 1 || b == -1) && n > 0 => Some(n as usize),
        _ => None,
    }
}

impl OnnxPolicy {
    /// Loads `model`, checks it against `cfg`, and returns it with the contract in force.
    pub fn load(
        model: &Path,
        cfg: &Config,
    ) -> Result<(OnnxPolicy, PolicyContract), PolicyLoadError> {
        Self::load_with(model, cfg, &SessionSettings::default())
    }

    /// [`OnnxPolicy::load`] with other session settings.
    pub fn load_with(
        model: &Path,
        cfg: &Config,
        settings: &SessionSettings,
    ) -> Result<(OnnxPolicy, PolicyContract), PolicyLoadError> {
        let env = environment()?;
        let model_err = |message: String| PolicyLoadError::Model {
            path: model.to_owned(),
            message,
        };
        if !model.exists() {
            return Err(model_err("no such file".into()));
        }
        let session = build_session(env, model, settings).map_err(|e| model_err(e.to_string()))?;
        let name = model.display().to_string();
        let inputs = session.inputs();
        if inputs.len() != 1 {
            return Err(model_err(format!(
                "has {} inputs, expected one ({INPUT_NAME:?})",
                inputs.len()
            )));
        }
        let input_len = flat_len(inputs[0].dtype()).ok_or_else(|| {
            model_err(format!(
                "input {:?} is {:?}, expected a float tensor [1, H*N]",
                inputs[0].name(),
                inputs[0].dtype()
            ))
        })?;
        let output_len = |n: &str| {
            session
                .outputs()
                .iter()
                .find(|o| o.name() == n)
                .and_then(|o| flat_len(o.dtype()))
        };
        let shapes = ModelShapes {
            input_name: inputs[0].name().to_owned(),
            input_len,
            actions_len: output_len(ACTIONS_NAME),
            est_vel_len: output_len(EST_VEL_NAME),
        };
        let metadata = session
            .metadata()
            .map_err(|e| model_err(e.to_string()))?
            .custom(METADATA_KEY);
        let contract = PolicyContract::resolve(&name, &shapes, metadata.as_deref(), cfg)?;

        let ort_err = |e: ort::Error| model_err(e.to_string());
        let alloc = Allocator::default();
        let mut input = Tensor::<f32>::new(&alloc, [1usize, input_len]).map_err(ort_err)?;
        let actions = Tensor::<f32>::new(&alloc, [1usize, 12]).map_err(ort_err)?;
        let est_vel = Tensor::<f32>::new(&alloc, [1usize, 3]).map_err(ort_err)?;
        let io = if settings.io_binding {
            let mut binding = session.create_binding().map_err(ort_err)?;
            // Bound by pointer, not through `bind_input`, which may bind a copy: the values
            // written into `input` before each run must be the ones the run reads.
            let name = std::ffi::CString::new(shapes.input_name.as_str())
                .map_err(|e| model_err(e.to_string()))?;
            // SAFETY: both pointers are live: the binding and the tensor are kept together in
            // `self` and the tensor's buffer never moves.
            unsafe {
                ort::Error::result_from_status((ort::api().BindInput)(
                    binding.ptr_mut(),
                    name.as_ptr(),
                    input.ptr_mut(),
                ))
            }
            .map_err(ort_err)?;
            let (mut actions, mut est_vel) = (actions, est_vel);
            binding
                .bind_output(ACTIONS_NAME, &mut actions)
                .map_err(ort_err)?;
            binding
                .bind_output(EST_VEL_NAME, &mut est_vel)
                .map_err(ort_err)?;
            Io::Bound {
                binding: Box::new(binding),
                actions,
                est_vel,
            }
        } else {
            Io::Named(
                RunOptions::new().map_err(ort_err)?.with_outputs(
                    OutputSelector::default()
                        .preallocate(ACTIONS_NAME, actions)
                        .preallocate(EST_VEL_NAME, est_vel),
                ),
            )
        };
        let mut policy = OnnxPolicy {
            session,
            input,
            io,
            input_len,
        };
        // ONNX Runtime plans its memory on the first runs: do them here, not in the loop,
        // where they took tens of milliseconds.
        let zeros = vec![0.0; input_len];
        let (mut a, mut v) = ([0.0; 12], [0.0; 3]);
        for _ in 0..3 {
            policy
                .infer(&zeros, &mut a, &mut v)
                .map_err(|e| model_err(format!("a first inference on zeros failed: {e}")))?;
        }
        Ok((policy, contract))
    }

    pub fn input_len(&self) -> usize {
        self.input_len
    }
}

impl PolicyEngine for OnnxPolicy {
    fn infer(
        &mut self,
        obs_history: &[f32],
        actions: &mut [f32; 12],
        est_vel: &mut [f32; 3],
    ) -> Result<(), InferError> {
        if obs_history.len() != self.input_len {
            return Err(InferError::Runtime);
        }
        self.input
            .extract_tensor_mut()
            .1
            .copy_from_slice(obs_history);
        let copy_out = |a: &[f32], v: &[f32], actions: &mut [f32; 12], est_vel: &mut [f32; 3]| {
            if a.len() != 12 || v.len() != 3 {
                return Err(InferError::Runtime);
            }
            actions.copy_from_slice(a);
            est_vel.copy_from_slice(v);
            Ok(())
        };
        match &mut self.io {
            Io::Named(run_opts) => {
                let out = self
                    .session
                    .run_with_options(ort::inputs![&self.input], run_opts)
                    .map_err(|_| InferError::Runtime)?;
                let a = out[ACTIONS_NAME]
                    .try_extract_tensor::<f32>()
                    .map_err(|_| InferError::Runtime)?
                    .1;
                let v = out[EST_VEL_NAME]
                    .try_extract_tensor::<f32>()
                    .map_err(|_| InferError::Runtime)?
                    .1;
                copy_out(a, v, actions, est_vel)
            }
            Io::Bound {
                binding,
                actions: a,
                est_vel: v,
            } => {
                // `Session::run_binding` collects the outputs into new values (allocating);
                // the bound tensors already hold them, so run the binding directly.
                // SAFETY: the session and binding are live and belong together.
                let status = unsafe {
                    (ort::api().RunWithBinding)(
                        self.session.ptr_mut(),
                        std::ptr::null(),
                        binding.ptr(),
                    )
                };
                // SAFETY: a status returned by the API, released by this call.
                unsafe { ort::Error::result_from_status(status) }
                    .map_err(|_| InferError::Runtime)?;
                copy_out(a.extract_tensor().1, v.extract_tensor().1, actions, est_vel)
            }
        }
    }
}
