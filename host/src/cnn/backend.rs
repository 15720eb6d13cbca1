//! Which inference engine runs the ONNX graphs: tract (pure Rust, always there) or the
//! real ONNX Runtime (the `onnxruntime` cargo feature, its shared library opened at run
//! time). `ort` takes its engine once per process ([`ort::set_api`] is a once-cell), so
//! the first [`init`] decides and later calls must agree.

use std::path::PathBuf;
use std::sync::OnceLock;

use super::CnnError;

/// What the user asked for (`--backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BackendChoice {
    /// ONNX Runtime when its library is found (and this build has the `onnxruntime`
    /// feature), else tract.
    #[default]
    Auto,
    /// tract: pure Rust, no set-up.
    Tract,
    /// ONNX Runtime 1.31 (`libonnxruntime.so`, see `ORT_DYLIB_PATH`).
    Onnxruntime,
}

/// The engine in use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Backend {
    /// tract, through ort-tract.
    Tract,
    /// ONNX Runtime, from this library file, of this version.
    OnnxRuntime {
        /// The shared library opened.
        library: PathBuf,
        /// Its version string (`1.31.1`).
        version: String,
    },
}

impl Backend {
    /// `tract` or `onnxruntime`.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Tract => "tract",
            Backend::OnnxRuntime { .. } => "onnxruntime",
        }
    }

    /// One line for the user: the engine, and for ONNX Runtime its version and file.
    pub fn describe(&self) -> String {
        match self {
            Backend::Tract => "tract (pure Rust, ort-tract 0.5)".into(),
            Backend::OnnxRuntime { library, version } => {
                format!("onnxruntime {version} ({})", library.display())
            }
        }
    }
}

struct Chosen {
    backend: Backend,
    environment: ort::environment::Environment,
}

static CHOSEN: OnceLock<Chosen> = OnceLock::new();

/// Sets up the engine (once per process) and returns it with ort's environment. A
/// second call with another explicit choice than the first is an error.
pub fn init(
    choice: BackendChoice,
) -> Result<(&'static Backend, &'static ort::environment::Environment), CnnError> {
    if let Some(c) = CHOSEN.get() {
        return agree(c, choice);
    }
    let backend = match choice {
        BackendChoice::Tract => {
            ort::set_api(ort_tract::api());
            Backend::Tract
        }
        BackendChoice::Onnxruntime => onnxruntime::load()?,
        BackendChoice::Auto => match onnxruntime::load() {
            Ok(b) => b,
            Err(_) => {
                ort::set_api(ort_tract::api());
                Backend::Tract
            }
        },
    };
    let environment = ort::init().with_name("zfocus").build().map_err(|e| {
        CnnError::Backend(format!(
            "{}: cannot create the environment: {e}",
            backend.name()
        ))
    })?;
    // Another thread may have won the race; then its choice stands (set_api kept its API).
    let c = CHOSEN.get_or_init(|| Chosen {
        backend,
        environment,
    });
    agree(c, choice)
}

fn agree(
    c: &'static Chosen,
    choice: BackendChoice,
) -> Result<(&'static Backend, &'static ort::environment::Environment), CnnError> {
    let ok = match choice {
        BackendChoice::Auto => true,
        BackendChoice::Tract => c.backend == Backend::Tract,
        BackendChoice::Onnxruntime => c.backend != Backend::Tract,
    };
    if ok {
        Ok((&c.backend, &c.environment))
    } else {
        Err(CnnError::Backend(format!(
            "this process already runs its models on {}; ort takes one engine per process",
            c.backend.name()
        )))
    }
}

/// Where `libonnxruntime` is looked for, in order: `$ORT_DYLIB_PATH`; beside the
/// executable; `onnxruntime/` in the executable's folder and its two parents (so
/// `target/onnxruntime/`, where `scripts/fetch-onnxruntime.sh` puts it, serves
/// `target/debug/zfocus` and the test binaries in `target/debug/deps/`).
pub fn onnxruntime_candidates() -> Vec<PathBuf> {
    const NAMES: [&str; 2] = ["libonnxruntime.so.1.31.1", "libonnxruntime.so"];
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push(PathBuf::from(p));
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(PathBuf::from))
    {
        for n in NAMES {
            out.push(dir.join(n));
        }
        for up in dir.ancestors().take(3) {
            for n in NAMES {
                out.push(up.join("onnxruntime").join(n));
            }
        }
    }
    out
}

#[cfg(not(feature = "onnxruntime"))]
mod onnxruntime {
    use super::{Backend, CnnError};

    pub(super) fn load() -> Result<Backend, CnnError> {
        Err(CnnError::Backend(
            "onnxruntime: this zfocus was built without the `onnxruntime` feature (cargo build --release --features onnxruntime); use --backend tract".into(),
        ))
    }
}

#[cfg(feature = "onnxruntime")]
#[allow(unsafe_code)]
mod onnxruntime {
    use std::ffi::CStr;
    use std::path::Path;

    use super::{onnxruntime_candidates, Backend, CnnError};

    pub(super) fn load() -> Result<Backend, CnnError> {
        let candidates = onnxruntime_candidates();
        let Some(path) = candidates.iter().find(|p| p.is_file()) else {
            let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
            return Err(CnnError::Backend(format!(
                "onnxruntime: libonnxruntime not found (tried {}); set ORT_DYLIB_PATH, run scripts/fetch-onnxruntime.sh, or use --backend tract",
                tried.join(", ")
            )));
        };
        let (api, version) = open(path).map_err(|e| {
            CnnError::Backend(format!("onnxruntime: cannot use {}: {e}", path.display()))
        })?;
        ort::set_api(api);
        Ok(Backend::OnnxRuntime {
            library: path.clone(),
            version,
        })
    }

    /// Opens the library and takes its API table at the level ort was built for.
    fn open(path: &Path) -> Result<(ort::sys::OrtApi, String), String> {
        // SAFETY: loading a shared library runs its initialisers; this is the ONNX
        // Runtime library the user pointed us at (or the one fetched by our script),
        // whose initialisers are sound. The library stays loaded for the whole process
        // (forgotten below), so every pointer taken from it stays valid.
        let lib = unsafe { libloading::Library::new(path) }.map_err(|e| e.to_string())?;
        // SAFETY: `OrtGetApiBase` has this signature in every ONNX Runtime release
        // (onnxruntime_c_api.h); a library without the symbol is refused by `get`.
        let get_base: libloading::Symbol<unsafe extern "C" fn() -> *const ort::sys::OrtApiBase> =
            unsafe { lib.get(b"OrtGetApiBase\0") }
                .map_err(|e| format!("not an ONNX Runtime library ({e})"))?;
        // SAFETY: calling the library's own entry point, which takes no arguments.
        let base = unsafe { get_base() };
        if base.is_null() {
            return Err("OrtGetApiBase returned null".into());
        }
        // SAFETY: `base` is non-null and points at the library's static OrtApiBase; its
        // GetVersionString returns a static NUL-terminated string.
        let version = unsafe {
            let v = ((*base).GetVersionString)();
            if v.is_null() {
                String::from("?")
            } else {
                CStr::from_ptr(v).to_string_lossy().into_owned()
            }
        };
        // SAFETY: as above; GetApi returns null for an API level the library lacks.
        let api = unsafe { ((*base).GetApi)(ort::sys::ORT_API_VERSION) };
        if api.is_null() {
            return Err(format!(
                "version {version} does not offer ONNX Runtime API level {} (1.{} or newer is needed)",
                ort::sys::ORT_API_VERSION,
                ort::sys::ORT_API_VERSION
            ));
        }
        // SAFETY: `api` is non-null and points at the library's static OrtApi table of
        // the requested level; copying it (a table of function pointers) is what
        // `ort::set_api` expects, and the library is never unloaded.
        let table = unsafe { std::ptr::read(api) };
        std::mem::forget(lib);
        Ok((table, version))
    }
}
