//! The oneDNN C API, 2.x (Debian's `libdnnl2`) or 3.x (`libdnnl.so.3`, e.g. the pinned
//! `onednn-cpu-gomp` wheel), loaded at run time with `libloading`: the few types, constants and
//! functions the linear layers need (where the two versions differ, both), the library and its
//! CPU engine, per-thread streams, and owned memory descriptors, primitive descriptors and
//! memories that free themselves.
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::OnceLock;

pub(super) type Status = c_int;
pub(super) type Handle = *mut c_void;

/// `dnnl_memory_desc_t` of oneDNN 2.x (696 bytes); opaque here, sized with headroom.
#[repr(C, align(8))]
pub(super) struct MemDesc([u8; 1024]);

/// A memory descriptor as the C API takes it: a pointer to 2.x's struct, or 3.x's handle.
pub(super) type MdPtr = *const c_void;
/// `dnnl_matmul_desc_t` of oneDNN 2.x (2,800 bytes), with headroom.
#[repr(C, align(8))]
pub(super) struct MatmulDesc([u8; 4096]);

#[repr(C)]
pub(super) struct ExecArg {
    pub(super) arg: c_int,
    pub(super) memory: Handle,
}

#[repr(C)]
pub(super) struct Version {
    pub(super) major: c_int,
    pub(super) minor: c_int,
    pub(super) patch: c_int,
    pub(super) hash: *const c_char,
    pub(super) cpu_runtime: u32,
    pub(super) gpu_runtime: u32,
}

pub(super) const DNNL_SUCCESS: Status = 0;
pub(super) const ENGINE_CPU: c_int = 1;
pub(super) const STREAM_DEFAULT: u32 = 1;
pub(super) const DT_BF16: c_int = 2;
pub(super) const DT_F32: c_int = 3;
pub(super) const DT_S32: c_int = 4;
pub(super) const DT_S8: c_int = 5;
pub(super) const DT_U8: c_int = 6;
pub(super) const TAG_ANY: c_int = 1;
pub(super) const TAG_AB: c_int = 3;
/// `dnnl_ba`: 22 in 2.x, 14 in 3.x.
const TAG_BA_V2: c_int = 22;
const TAG_BA_V3: c_int = 14;
pub(super) const QUERY_IMPL_INFO_STR: c_int = 8;
pub(super) const QUERY_WEIGHTS_MD: c_int = 131;
pub(super) const ARG_SRC: c_int = 1;
pub(super) const ARG_DST: c_int = 17;
pub(super) const ARG_WEIGHTS: c_int = 33;
pub(super) const ARG_BIAS: c_int = 41;
/// `dnnl_eltwise_gelu_erf`: 48 in 2.x, 49 in 3.x.
const ALG_GELU_ERF_V2: c_int = 48;
const ALG_GELU_ERF_V3: c_int = 49;
/// `dnnl_cpu_isa_avx512_core_bf16`: the ISA bits that native bf16 needs.
const ISA_AVX512_CORE_BF16: c_int = 0xe7;
/// `dnnl_cpu_isa_avx512_core_amx`: 0x3e7 in 2.x, 0xfef in 3.x.
const ISA_AVX512_CORE_AMX_V2: c_int = 0x3e7;
const ISA_AVX512_CORE_AMX_V3: c_int = 0xfef;

macro_rules! api {
    ($api:ident { $($name:ident : $sym:literal => fn($($arg:ty),*) -> $ret:ty;)* }) => {
        pub(super) struct $api {
            _lib: libloading::Library,
            $(pub(super) $name: unsafe extern "C" fn($($arg),*) -> $ret,)*
        }
        impl $api {
            pub(super) fn load(path: &str) -> Result<Self, String> {
                // SAFETY: loading oneDNN runs its (well-behaved) library constructors only.
                let lib = unsafe { libloading::Library::new(path) }
                    .map_err(|e| format!("cannot load {path}: {e}"))?;
                $(
                    // SAFETY: the signature is oneDNN 2.x's, checked against its version below.
                    let $name = unsafe {
                        *lib.get::<unsafe extern "C" fn($($arg),*) -> $ret>($sym)
                            .map_err(|e| format!("{path} has no {}: {e}",
                                String::from_utf8_lossy(&$sym[..$sym.len() - 1])))?
                    };
                )*
                Ok(Self { _lib: lib, $($name,)* })
            }
        }
    };
}

api! { Api {
    version: b"dnnl_version\0" => fn() -> *const Version;
    effective_isa: b"dnnl_get_effective_cpu_isa\0" => fn() -> c_int;
    engine_create: b"dnnl_engine_create\0" => fn(*mut Handle, c_int, usize) -> Status;
    stream_create: b"dnnl_stream_create\0" => fn(*mut Handle, Handle, u32) -> Status;
    stream_wait: b"dnnl_stream_wait\0" => fn(Handle) -> Status;
    stream_destroy: b"dnnl_stream_destroy\0" => fn(Handle) -> Status;
    attr_create: b"dnnl_primitive_attr_create\0" => fn(*mut Handle) -> Status;
    attr_destroy: b"dnnl_primitive_attr_destroy\0" => fn(Handle) -> Status;
    attr_set_post_ops: b"dnnl_primitive_attr_set_post_ops\0" => fn(Handle, Handle) -> Status;
    post_ops_create: b"dnnl_post_ops_create\0" => fn(*mut Handle) -> Status;
    post_ops_destroy: b"dnnl_post_ops_destroy\0" => fn(Handle) -> Status;
    pd_query_md: b"dnnl_primitive_desc_query_md\0" => fn(Handle, c_int, c_int) -> MdPtr;
    pd_query: b"dnnl_primitive_desc_query\0" => fn(Handle, c_int, c_int, *mut c_void) -> Status;
    pd_destroy: b"dnnl_primitive_desc_destroy\0" => fn(Handle) -> Status;
    reorder_pd_create: b"dnnl_reorder_primitive_desc_create\0" =>
        fn(*mut Handle, MdPtr, Handle, MdPtr, Handle, Handle) -> Status;
    primitive_create: b"dnnl_primitive_create\0" => fn(*mut Handle, Handle) -> Status;
    primitive_execute: b"dnnl_primitive_execute\0" =>
        fn(Handle, Handle, c_int, *const ExecArg) -> Status;
    primitive_destroy: b"dnnl_primitive_destroy\0" => fn(Handle) -> Status;
    memory_create: b"dnnl_memory_create\0" => fn(*mut Handle, MdPtr, Handle, *mut c_void) -> Status;
    memory_destroy: b"dnnl_memory_destroy\0" => fn(Handle) -> Status;
} }

api! { ApiV2 {
    md_init_by_tag: b"dnnl_memory_desc_init_by_tag\0" =>
        fn(*mut MemDesc, c_int, *const i64, c_int, c_int) -> Status;
    matmul_desc_init: b"dnnl_matmul_desc_init\0" =>
        fn(*mut MatmulDesc, MdPtr, MdPtr, MdPtr, MdPtr) -> Status;
    pd_create: b"dnnl_primitive_desc_create\0" =>
        fn(*mut Handle, *const c_void, Handle, Handle, Handle) -> Status;
    post_ops_append_eltwise: b"dnnl_post_ops_append_eltwise\0" =>
        fn(Handle, f32, c_int, f32, f32) -> Status;
    post_ops_append_sum: b"dnnl_post_ops_append_sum\0" => fn(Handle, f32) -> Status;
} }

api! { ApiV3 {
    md_create_with_tag: b"dnnl_memory_desc_create_with_tag\0" =>
        fn(*mut Handle, c_int, *const i64, c_int, c_int) -> Status;
    md_destroy: b"dnnl_memory_desc_destroy\0" => fn(Handle) -> Status;
    matmul_pd_create: b"dnnl_matmul_primitive_desc_create\0" =>
        fn(*mut Handle, Handle, MdPtr, MdPtr, MdPtr, MdPtr, Handle) -> Status;
    post_ops_append_eltwise: b"dnnl_post_ops_append_eltwise\0" =>
        fn(Handle, c_int, f32, f32) -> Status;
    post_ops_append_sum: b"dnnl_post_ops_append_sum\0" => fn(Handle, f32, i32, c_int) -> Status;
} }

/// The calls whose signatures differ between the major versions.
pub(super) enum Versioned {
    V2(ApiV2),
    V3(ApiV3),
}

/// An owned memory descriptor: 2.x's struct in a box, or 3.x's handle (destroyed on drop).
pub(super) struct Md {
    ptr: MdPtr,
    _v2: Option<Box<MemDesc>>,
    destroy: Option<unsafe extern "C" fn(Handle) -> Status>,
}

impl Md {
    pub(super) fn ptr(&self) -> MdPtr {
        self.ptr
    }
}

impl Drop for Md {
    fn drop(&mut self) {
        if let Some(destroy) = self.destroy {
            // SAFETY: a 3.x handle made by md_create_with_tag, destroyed once.
            unsafe {
                destroy(self.ptr as Handle);
            }
        }
    }
}

/// The loaded library and its CPU engine.
pub(super) struct Dnnl {
    pub(super) api: Api,
    versioned: Versioned,
    pub(super) engine: Handle,
    /// e.g. `oneDNN 2.7.3`.
    pub(super) version: String,
    /// The matrix units for bf16 (`AMX-BF16`, `AVX512-BF16`), or why there are none.
    pub(super) bf16_units: Result<&'static str, String>,
}

// SAFETY: oneDNN engines and primitives may be used from any thread; every stream here is
// created, used and destroyed by one call on one thread.
unsafe impl Send for Dnnl {}
unsafe impl Sync for Dnnl {}

pub(super) fn check(what: &str, s: Status) -> Result<(), String> {
    if s == DNNL_SUCCESS {
        Ok(())
    } else {
        Err(format!("oneDNN {what} failed (status {s})"))
    }
}

impl Dnnl {
    pub(super) fn open() -> Result<Self, String> {
        // A2R_DNNL_LIBRARY, else 3.x where the loader finds it (about 7% faster in bf16 than
        // Debian's 2.6 here; README § Measured), else 2.x; each loaded once.
        let (path, api) = match std::env::var("A2R_DNNL_LIBRARY") {
            Ok(p) => {
                let api = Api::load(&p)?;
                (p, api)
            }
            Err(_) => match Api::load("libdnnl.so.3") {
                Ok(api) => ("libdnnl.so.3".to_string(), api),
                Err(_) => ("libdnnl.so.2".to_string(), Api::load("libdnnl.so.2")?),
            },
        };
        // OpenMP's own wait policy stays (spin a little, then sleep): the work between two
        // matmuls runs on the same OpenMP threads (`model::parallel`), so nothing competes
        // with their spinning. Measured, 80 rollouts × 4 frames: passive 91 / 235 frames/s
        // (f32 / bf16), the default 113 / 310, active 103 / 285.
        // SAFETY: plain calls into the loaded library with valid out-pointers.
        unsafe {
            let v = &*(api.version)();
            let versioned = match (v.major, v.minor) {
                (2, 5..) => Versioned::V2(ApiV2::load(&path)?),
                (3, _) => Versioned::V3(ApiV3::load(&path)?),
                _ => {
                    return Err(format!(
                        "{path} is oneDNN {}.{}.{}; the oneDNN path needs 2.5–2.x or 3.x",
                        v.major, v.minor, v.patch
                    ))
                }
            };
            let amx = match versioned {
                Versioned::V2(_) => ISA_AVX512_CORE_AMX_V2,
                Versioned::V3(_) => ISA_AVX512_CORE_AMX_V3,
            };
            let isa = (api.effective_isa)();
            let bf16_units = if isa & amx == amx {
                Ok("AMX-BF16")
            } else if isa & ISA_AVX512_CORE_BF16 == ISA_AVX512_CORE_BF16 {
                Ok("AVX512-BF16")
            } else {
                Err(format!(
                    "this CPU has no AVX512-BF16 or AMX-BF16 (oneDNN ISA {isa:#x})"
                ))
            };
            let mut engine: Handle = std::ptr::null_mut();
            check(
                "engine_create",
                (api.engine_create)(&mut engine, ENGINE_CPU, 0),
            )?;
            Ok(Self {
                version: format!("oneDNN {}.{}.{}", v.major, v.minor, v.patch),
                bf16_units,
                api,
                versioned,
                engine,
            })
        }
    }

    /// `dnnl_ba` of this version.
    pub(super) fn tag_ba(&self) -> c_int {
        match self.versioned {
            Versioned::V2(_) => TAG_BA_V2,
            Versioned::V3(_) => TAG_BA_V3,
        }
    }

    pub(super) fn md(&self, dims: &[i64], dt: c_int, tag: c_int) -> Result<Md, String> {
        let n = dims.len() as c_int;
        match &self.versioned {
            Versioned::V2(v2) => {
                let mut md = Box::new(MemDesc([0; 1024]));
                // SAFETY: `md` is larger than oneDNN 2.x's descriptor; `dims` outlives the call.
                check("memory_desc_init", unsafe {
                    (v2.md_init_by_tag)(&mut *md, n, dims.as_ptr(), dt, tag)
                })?;
                Ok(Md {
                    ptr: &*md as *const MemDesc as MdPtr,
                    _v2: Some(md),
                    destroy: None,
                })
            }
            Versioned::V3(v3) => {
                let mut h: Handle = std::ptr::null_mut();
                // SAFETY: valid out-pointer; `dims` outlives the call.
                check("memory_desc_create", unsafe {
                    (v3.md_create_with_tag)(&mut h, n, dims.as_ptr(), dt, tag)
                })?;
                Ok(Md {
                    ptr: h as MdPtr,
                    _v2: None,
                    destroy: Some(v3.md_destroy),
                })
            }
        }
    }

    /// A matmul primitive descriptor with its epilogue: GELU (erf) when `gelu`, then, when
    /// `accumulate`, the sum post-op (the result is added to what the destination holds).
    pub(super) fn matmul_pd(
        &self,
        src: MdPtr,
        weights: MdPtr,
        bias: MdPtr,
        dst: MdPtr,
        gelu: bool,
        accumulate: bool,
    ) -> Result<PrimitiveDesc<'_>, String> {
        let api = &self.api;
        // SAFETY: descriptors are valid and outlive the calls; handles are destroyed below.
        unsafe {
            let mut attr: Handle = std::ptr::null_mut();
            check("attr_create", (api.attr_create)(&mut attr))?;
            let mut post: Handle = std::ptr::null_mut();
            let made = (|| {
                if gelu || accumulate {
                    check("post_ops_create", (api.post_ops_create)(&mut post))?;
                    if gelu {
                        check(
                            "append_eltwise",
                            match &self.versioned {
                                Versioned::V2(v2) => (v2.post_ops_append_eltwise)(
                                    post,
                                    1.0,
                                    ALG_GELU_ERF_V2,
                                    0.0,
                                    0.0,
                                ),
                                Versioned::V3(v3) => {
                                    (v3.post_ops_append_eltwise)(post, ALG_GELU_ERF_V3, 0.0, 0.0)
                                }
                            },
                        )?;
                    }
                    if accumulate {
                        check(
                            "append_sum",
                            match &self.versioned {
                                Versioned::V2(v2) => (v2.post_ops_append_sum)(post, 1.0),
                                // Zero point 0; data type undef: the destination's.
                                Versioned::V3(v3) => (v3.post_ops_append_sum)(post, 1.0, 0, 0),
                            },
                        )?;
                    }
                    check("set_post_ops", (api.attr_set_post_ops)(attr, post))?;
                }
                let mut pd: Handle = std::ptr::null_mut();
                match &self.versioned {
                    Versioned::V2(v2) => {
                        let mut desc = Box::new(MatmulDesc([0; 4096]));
                        check(
                            "matmul_desc_init",
                            (v2.matmul_desc_init)(&mut *desc, src, weights, bias, dst),
                        )?;
                        check(
                            "primitive_desc_create",
                            (v2.pd_create)(
                                &mut pd,
                                &*desc as *const MatmulDesc as *const c_void,
                                attr,
                                self.engine,
                                std::ptr::null_mut(),
                            ),
                        )?;
                    }
                    Versioned::V3(v3) => check(
                        "matmul_primitive_desc_create",
                        (v3.matmul_pd_create)(&mut pd, self.engine, src, weights, bias, dst, attr),
                    )?,
                }
                Ok(PrimitiveDesc { dnnl: self, pd })
            })();
            if !post.is_null() {
                (api.post_ops_destroy)(post);
            }
            (api.attr_destroy)(attr);
            made
        }
    }

    /// Copies `src` (laid out as `src_md`) into `dst` (a memory of layout `dst_md`).
    pub(super) fn reorder(
        &self,
        src_md: MdPtr,
        src: *mut c_void,
        dst_md: MdPtr,
        dst: &Memory<'_>,
    ) -> Result<(), String> {
        let src_mem = self.memory(src_md, src)?;
        let mut rpd: Handle = std::ptr::null_mut();
        // SAFETY: valid descriptors and engine.
        check("reorder_pd_create", unsafe {
            (self.api.reorder_pd_create)(
                &mut rpd,
                src_md,
                self.engine,
                dst_md,
                self.engine,
                std::ptr::null_mut(),
            )
        })?;
        let rpd = PrimitiveDesc {
            dnnl: self,
            pd: rpd,
        };
        let prim = rpd.primitive()?;
        let r = self.execute(
            prim,
            &[
                ExecArg {
                    arg: ARG_SRC,
                    memory: src_mem.mem,
                },
                ExecArg {
                    arg: ARG_DST,
                    memory: dst.mem,
                },
            ],
        );
        // SAFETY: created above, destroyed once.
        unsafe {
            (self.api.primitive_destroy)(prim);
        }
        r
    }

    pub(super) fn memory(&self, md: MdPtr, data: *mut c_void) -> Result<Memory<'_>, String> {
        let mut mem: Handle = std::ptr::null_mut();
        // SAFETY: `md` is valid; `data` is a buffer of at least the descriptor's size (or the
        // library's own allocation when it is DNNL_MEMORY_ALLOCATE).
        check("memory_create", unsafe {
            (self.api.memory_create)(&mut mem, md, self.engine, data)
        })?;
        Ok(Memory { dnnl: self, mem })
    }

    /// Runs `prim` with `args` on this thread's stream and waits for it.
    pub(super) fn execute(&self, prim: Handle, args: &[ExecArg]) -> Result<(), String> {
        let api = &self.api;
        let stream = STREAM.with(|s| s.get(self))?;
        // SAFETY: the primitive and memories are alive for the duration of the call; the
        // stream is this thread's own.
        unsafe {
            check(
                "execute",
                (api.primitive_execute)(prim, stream, args.len() as c_int, args.as_ptr()),
            )?;
            check("stream_wait", (api.stream_wait)(stream))
        }
    }
}

/// A oneDNN stream for the thread that owns it, created on first use (a stream must not be
/// used by two threads at once; creating one per call cost work on every matmul).
pub(super) struct ThreadStream(std::cell::Cell<Handle>);

impl ThreadStream {
    pub(super) fn get(&self, d: &Dnnl) -> Result<Handle, String> {
        if self.0.get().is_null() {
            let mut stream: Handle = std::ptr::null_mut();
            // SAFETY: valid engine and out-pointer.
            check("stream_create", unsafe {
                (d.api.stream_create)(&mut stream, d.engine, STREAM_DEFAULT)
            })?;
            self.0.set(stream);
        }
        Ok(self.0.get())
    }
}

impl Drop for ThreadStream {
    fn drop(&mut self) {
        let stream = self.0.get();
        if let (false, Ok(d)) = (stream.is_null(), dnnl()) {
            // SAFETY: created by stream_create on this thread, destroyed once.
            unsafe {
                (d.api.stream_destroy)(stream);
            }
        }
    }
}

thread_local! {
    static STREAM: ThreadStream = const { ThreadStream(std::cell::Cell::new(std::ptr::null_mut())) };
}

pub(super) struct PrimitiveDesc<'a> {
    pub(super) dnnl: &'a Dnnl,
    pub(super) pd: Handle,
}

impl PrimitiveDesc<'_> {
    pub(super) fn weights_md(&self) -> MdPtr {
        // SAFETY: valid pd; the pointer lives as long as it.
        unsafe { (self.dnnl.api.pd_query_md)(self.pd, QUERY_WEIGHTS_MD, 0) }
    }

    pub(super) fn implementation(&self) -> String {
        let mut s: *const c_char = std::ptr::null();
        // SAFETY: the query writes a pointer to a string owned by the pd.
        unsafe {
            if (self.dnnl.api.pd_query)(
                self.pd,
                QUERY_IMPL_INFO_STR,
                0,
                &mut s as *mut *const c_char as *mut c_void,
            ) != DNNL_SUCCESS
                || s.is_null()
            {
                return "unknown".into();
            }
            CStr::from_ptr(s).to_string_lossy().into_owned()
        }
    }

    pub(super) fn primitive(&self) -> Result<Handle, String> {
        let mut p: Handle = std::ptr::null_mut();
        // SAFETY: valid pd.
        check("primitive_create", unsafe {
            (self.dnnl.api.primitive_create)(&mut p, self.pd)
        })?;
        Ok(p)
    }
}

impl Drop for PrimitiveDesc<'_> {
    fn drop(&mut self) {
        // SAFETY: created by pd_create, destroyed once.
        unsafe {
            (self.dnnl.api.pd_destroy)(self.pd);
        }
    }
}

pub(super) struct Memory<'a> {
    pub(super) dnnl: &'a Dnnl,
    pub(super) mem: Handle,
}

impl Drop for Memory<'_> {
    fn drop(&mut self) {
        // SAFETY: created by memory_create, destroyed once.
        unsafe {
            (self.dnnl.api.memory_destroy)(self.mem);
        }
    }
}

pub(super) static DNNL: OnceLock<Result<Dnnl, String>> = OnceLock::new();

pub(super) fn dnnl() -> Result<&'static Dnnl, String> {
    DNNL.get_or_init(Dnnl::open).as_ref().map_err(Clone::clone)
}
