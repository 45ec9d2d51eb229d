//! Where this process sits in a job, read from the variables torchrun or Slurm set.
//!
//! torchrun (and `nrseg-train launch`): `RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`,
//! `MASTER_PORT`, all required once `RANK` or `WORLD_SIZE` is set. Slurm (`srun`), read when
//! neither is set: `SLURM_PROCID` (rank), `SLURM_NTASKS` (world size), `SLURM_LOCALID` (local
//! rank); `MASTER_ADDR` when set, else the first host of the step's node list
//! (`SLURM_STEP_NODELIST`, else `SLURM_JOB_NODELIST`, else `SLURM_NODELIST`), where task 0 runs
//! under Slurm's default block distribution; `MASTER_PORT` when set, else
//! `15000 + SLURM_JOB_ID mod 10000`, the rule PyTorch Lightning uses, so two jobs sharing a
//! node do not meet on one port. torchrun's variables win when both are present (`srun
//! torchrun ...`). With neither, the process runs alone ([`DistEnv::from_env`] gives `None`).
//!
//! torchrun's elastic agent hosts the store itself and says so with
//! `TORCHELASTIC_USE_AGENT_STORE=True`: then every rank connects as a client, as
//! torch.distributed's `_create_c10d_store` does (`torch/distributed/rendezvous.py`), and the
//! keys of restart `TORCHELASTIC_RESTART_COUNT` are kept apart from an earlier attempt's.

use std::ops::Range;

use thiserror::Error;

/// The largest world this crate accepts (a bound on a count that comes from the environment).
pub const MAX_WORLD_SIZE: usize = 1 << 16;

/// A variable of the launch environment that is missing or does not parse.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum EnvError {
    /// A required variable is not set.
    #[error("{var} is not set ({launcher} sets it; {hint})")]
    Missing {
        /// The variable.
        var: &'static str,
        /// Which launcher's variables were being read.
        launcher: Launcher,
        /// What it is for.
        hint: &'static str,
    },
    /// A variable is set to something unusable.
    #[error("{var}={value:?} is not valid: {reason}")]
    Invalid {
        /// The variable.
        var: &'static str,
        /// Its value.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// Who started the process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Launcher {
    /// torchrun, `nrseg-train launch` or anything else that sets torchrun's variables.
    Torchrun,
    /// Slurm's `srun`.
    Slurm,
}

impl std::fmt::Display for Launcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Launcher::Torchrun => "torchrun",
            Launcher::Slurm => "srun",
        })
    }
}

/// One process's place in a job and the rendezvous address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DistEnv {
    /// This process's rank, `0..world_size`.
    pub rank: usize,
    /// The number of processes.
    pub world_size: usize,
    /// The rank among the processes of this node: the CUDA device it uses.
    pub local_rank: usize,
    /// The host of rank 0, which serves the rendezvous store.
    pub master_addr: String,
    /// The store's port.
    pub master_port: u16,
    /// Whose variables these were.
    pub launcher: Launcher,
    /// torchrun's agent hosts the store on `master_addr:master_port` (rank 0 does not).
    pub agent_store: bool,
    /// torchrun's restart count (0 on the first attempt and outside torchrun).
    pub restart: u64,
}

impl DistEnv {
    /// Reads the process environment; `None` when no launcher variable is set.
    pub fn from_env() -> Result<Option<Self>, EnvError> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// Reads the variables through `var` (the process environment in [`DistEnv::from_env`]).
    ///
    /// ```
    /// use nrseg_dist::{DistEnv, Launcher};
    /// let vars = [("SLURM_PROCID", "3"), ("SLURM_NTASKS", "8"), ("SLURM_LOCALID", "3"),
    ///             ("SLURM_JOB_NODELIST", "gpu[07-08]"), ("SLURM_JOB_ID", "4242")];
    /// let env = DistEnv::from_vars(|k| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string()))
    ///     .unwrap()
    ///     .unwrap();
    /// assert_eq!((env.rank, env.world_size, env.local_rank), (3, 8, 3));
    /// assert_eq!((env.master_addr.as_str(), env.master_port), ("gpu07", 15000 + 4242));
    /// assert_eq!(env.launcher, Launcher::Slurm);
    /// ```
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, EnvError> {
        let set = |name: &str| var(name).filter(|v| !v.trim().is_empty());
        if set("RANK").is_some() || set("WORLD_SIZE").is_some() {
            let need = |name: &'static str, hint: &'static str| {
                set(name).ok_or(EnvError::Missing { var: name, launcher: Launcher::Torchrun, hint })
            };
            let world_size = world_size("WORLD_SIZE", &need("WORLD_SIZE", "the number of processes")?)?;
            let rank = index("RANK", &need("RANK", "this process's rank")?, world_size)?;
            let local_rank =
                index("LOCAL_RANK", &need("LOCAL_RANK", "this process's GPU is cuda:LOCAL_RANK")?, world_size)?;
            let master_addr = address("MASTER_ADDR", &need("MASTER_ADDR", "the host of rank 0")?)?;
            let master_port = port("MASTER_PORT", &need("MASTER_PORT", "the rendezvous port on MASTER_ADDR")?)?;
            let agent_store = set("TORCHELASTIC_USE_AGENT_STORE").is_some_and(|v| v == "True");
            let restart = match set("TORCHELASTIC_RESTART_COUNT") {
                Some(v) => v.trim().parse().map_err(|_| EnvError::Invalid {
                    var: "TORCHELASTIC_RESTART_COUNT",
                    value: v.clone(),
                    reason: "not a whole number".into(),
                })?,
                None => 0,
            };
            return Ok(Some(DistEnv {
                rank,
                world_size,
                local_rank,
                master_addr,
                master_port,
                launcher: Launcher::Torchrun,
                agent_store,
                restart,
            }));
        }
        if set("SLURM_PROCID").is_none() {
            return Ok(None);
        }
        let need = |name: &'static str, hint: &'static str| {
            set(name).ok_or(EnvError::Missing { var: name, launcher: Launcher::Slurm, hint })
        };
        let world_size = world_size("SLURM_NTASKS", &need("SLURM_NTASKS", "the number of tasks")?)?;
        let rank = index("SLURM_PROCID", &need("SLURM_PROCID", "this task's rank")?, world_size)?;
        let local_rank =
            index("SLURM_LOCALID", &need("SLURM_LOCALID", "this task's GPU is cuda:SLURM_LOCALID")?, world_size)?;
        let master_addr = if let Some(addr) = set("MASTER_ADDR") {
            address("MASTER_ADDR", &addr)?
        } else {
            let (name, list) = ["SLURM_STEP_NODELIST", "SLURM_JOB_NODELIST", "SLURM_NODELIST"]
                .into_iter()
                .find_map(|name| set(name).map(|list| (name, list)))
                .ok_or(EnvError::Missing {
                    var: "MASTER_ADDR",
                    launcher: Launcher::Slurm,
                    hint: "or SLURM_JOB_NODELIST, whose first host is taken for it",
                })?;
            first_host(&list).ok_or_else(|| EnvError::Invalid {
                var: name,
                value: list.clone(),
                reason: "not a Slurm host list".into(),
            })?
        };
        let master_port = if let Some(p) = set("MASTER_PORT") {
            port("MASTER_PORT", &p)?
        } else {
            let job = set("SLURM_JOB_ID").ok_or(EnvError::Missing {
                var: "MASTER_PORT",
                launcher: Launcher::Slurm,
                hint: "or SLURM_JOB_ID, which gives 15000 + SLURM_JOB_ID mod 10000",
            })?;
            let id: u64 = job.trim().parse().map_err(|_| EnvError::Invalid {
                var: "SLURM_JOB_ID",
                value: job.clone(),
                reason: "not a job number".into(),
            })?;
            15000 + (id % 10000) as u16
        };
        Ok(Some(DistEnv {
            rank,
            world_size,
            local_rank,
            master_addr,
            master_port,
            launcher: Launcher::Slurm,
            agent_store: false,
            restart: 0,
        }))
    }

    /// `master_addr:master_port`, as messages show it.
    pub fn master(&self) -> String {
        format!("{}:{}", self.master_addr, self.master_port)
    }
}

fn world_size(var: &'static str, value: &str) -> Result<usize, EnvError> {
    let n: usize = value.trim().parse().map_err(|_| EnvError::Invalid {
        var,
        value: value.to_owned(),
        reason: "not a whole number".into(),
    })?;
    if n == 0 || n > MAX_WORLD_SIZE {
        return Err(EnvError::Invalid {
            var,
            value: value.to_owned(),
            reason: format!("the world size must be in 1..={MAX_WORLD_SIZE}"),
        });
    }
    Ok(n)
}

fn index(var: &'static str, value: &str, world_size: usize) -> Result<usize, EnvError> {
    let i: usize = value.trim().parse().map_err(|_| EnvError::Invalid {
        var,
        value: value.to_owned(),
        reason: "not a whole number".into(),
    })?;
    let range: Range<usize> = 0..world_size;
    if !range.contains(&i) {
        return Err(EnvError::Invalid {
            var,
            value: value.to_owned(),
            reason: format!("must be below the world size {world_size}"),
        });
    }
    Ok(i)
}

fn address(var: &'static str, value: &str) -> Result<String, EnvError> {
    let host = value.trim();
    if host.chars().any(|c| c.is_whitespace() || c == '/') {
        return Err(EnvError::Invalid { var, value: value.to_owned(), reason: "not a host name or address".into() });
    }
    Ok(host.to_owned())
}

fn port(var: &'static str, value: &str) -> Result<u16, EnvError> {
    match value.trim().parse::<u16>() {
        Ok(p) if p > 0 => Ok(p),
        _ => Err(EnvError::Invalid { var, value: value.to_owned(), reason: "not a port in 1..=65535".into() }),
    }
}

/// The first host of a Slurm host list (`node[01-04,07],login1` -> `node01`,
/// `rack[1-2]-gpu[3,5]` -> `rack1-gpu3`); `None` when it does not parse.
///
/// ```
/// assert_eq!(nrseg_dist::env::first_host("gpu[007-012],cpu1").as_deref(), Some("gpu007"));
/// assert_eq!(nrseg_dist::env::first_host("a1,a2").as_deref(), Some("a1"));
/// ```
pub fn first_host(list: &str) -> Option<String> {
    // The first host expression: up to the first comma outside brackets.
    let mut depth = 0usize;
    let mut end = list.len();
    for (i, c) in list.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth = depth.checked_sub(1)?,
            ',' if depth == 0 => {
                end = i;
                break;
            }
            _ => {}
        }
    }
    let expr = list[..end].trim();
    // Each bracket group contributes the start of its first range, as written (zero padding
    // kept: `[007-012]` -> `007`).
    let mut host = String::new();
    let mut rest = expr;
    while let Some(open) = rest.find('[') {
        host.push_str(&rest[..open]);
        let close = rest[open..].find(']')? + open;
        let group = &rest[open + 1..close];
        let first = group.split(',').next()?.split('-').next()?.trim();
        if first.is_empty() || !first.chars().all(|c| c.is_ascii_digit()) {
            return None;
        }
        host.push_str(first);
        rest = &rest[close + 1..];
    }
    if rest.contains(']') {
        return None;
    }
    host.push_str(rest);
    (!host.is_empty()).then_some(host)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(vars: &[(&str, &str)]) -> Result<Option<DistEnv>, EnvError> {
        DistEnv::from_vars(|k| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| (*v).to_owned()))
    }

    const TORCHRUN: [(&str, &str); 5] = [
        ("RANK", "1"),
        ("WORLD_SIZE", "4"),
        ("LOCAL_RANK", "1"),
        ("MASTER_ADDR", "10.0.0.7"),
        ("MASTER_PORT", "29500"),
    ];

    #[test]
    fn no_launcher_variables_means_a_single_process() {
        assert_eq!(read(&[("PATH", "/bin")]), Ok(None));
    }

    #[test]
    fn torchrun_variables_give_rank_world_and_address() {
        let env = read(&TORCHRUN).unwrap().unwrap();
        assert_eq!(
            env,
            DistEnv {
                rank: 1,
                world_size: 4,
                local_rank: 1,
                master_addr: "10.0.0.7".into(),
                master_port: 29500,
                launcher: Launcher::Torchrun,
                agent_store: false,
                restart: 0,
            }
        );
        assert_eq!(env.master(), "10.0.0.7:29500");
    }

    #[test]
    fn torchruns_agent_store_and_restart_count_are_read() {
        let mut vars = TORCHRUN.to_vec();
        vars.extend([("TORCHELASTIC_USE_AGENT_STORE", "True"), ("TORCHELASTIC_RESTART_COUNT", "2")]);
        let env = read(&vars).unwrap().unwrap();
        assert!(env.agent_store);
        assert_eq!(env.restart, 2);
        vars[5].1 = "False";
        assert!(!read(&vars).unwrap().unwrap().agent_store);
        vars[6].1 = "two";
        match read(&vars) {
            Err(EnvError::Invalid { var: "TORCHELASTIC_RESTART_COUNT", .. }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn each_missing_torchrun_variable_is_named() {
        for skip in ["WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"] {
            let vars: Vec<_> = TORCHRUN.iter().copied().filter(|(k, _)| *k != skip).collect();
            match read(&vars) {
                Err(EnvError::Missing { var, launcher: Launcher::Torchrun, .. }) => assert_eq!(var, skip),
                other => panic!("without {skip}: {other:?}"),
            }
            let message = read(&vars).unwrap_err().to_string();
            assert!(message.starts_with(&format!("{skip} is not set")), "{message}");
        }
    }

    #[test]
    fn bad_values_name_the_variable_and_the_value() {
        let cases = [
            ("WORLD_SIZE", "0"),
            ("WORLD_SIZE", "four"),
            ("WORLD_SIZE", "70000"),
            ("RANK", "4"),
            ("RANK", "-1"),
            ("LOCAL_RANK", "9"),
            ("MASTER_PORT", "0"),
            ("MASTER_PORT", "70000"),
            ("MASTER_ADDR", "host name"),
        ];
        for (name, value) in cases {
            let vars: Vec<_> = TORCHRUN.iter().map(|&(k, v)| if k == name { (k, value) } else { (k, v) }).collect();
            match read(&vars) {
                Err(EnvError::Invalid { var, value: got, .. }) => assert_eq!((var, got.as_str()), (name, value)),
                other => panic!("{name}={value}: {other:?}"),
            }
        }
    }

    #[test]
    fn torchrun_variables_win_over_slurm_ones() {
        let mut vars = TORCHRUN.to_vec();
        vars.extend([("SLURM_PROCID", "0"), ("SLURM_NTASKS", "2"), ("SLURM_LOCALID", "0")]);
        assert_eq!(read(&vars).unwrap().unwrap().launcher, Launcher::Torchrun);
    }

    #[test]
    fn slurm_takes_the_first_host_of_the_step_and_a_port_from_the_job() {
        let vars = [
            ("SLURM_PROCID", "5"),
            ("SLURM_NTASKS", "16"),
            ("SLURM_LOCALID", "5"),
            ("SLURM_STEP_NODELIST", "dgx[12-13]"),
            ("SLURM_JOB_NODELIST", "dgx[11-13]"),
            ("SLURM_JOB_ID", "123456"),
        ];
        let env = read(&vars).unwrap().unwrap();
        assert_eq!((env.rank, env.world_size, env.local_rank), (5, 16, 5));
        assert_eq!(env.master(), "dgx12:18456");
    }

    #[test]
    fn slurm_master_variables_override_the_derived_ones() {
        let vars = [
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_LOCALID", "0"),
            ("SLURM_JOB_NODELIST", "n[1-2]"),
            ("MASTER_ADDR", "head"),
            ("MASTER_PORT", "40000"),
        ];
        assert_eq!(read(&vars).unwrap().unwrap().master(), "head:40000");
    }

    #[test]
    fn slurm_without_a_node_list_or_a_job_id_names_what_to_set() {
        let base = [("SLURM_PROCID", "0"), ("SLURM_NTASKS", "2"), ("SLURM_LOCALID", "0")];
        match read(&base) {
            Err(EnvError::Missing { var: "MASTER_ADDR", launcher: Launcher::Slurm, .. }) => {}
            other => panic!("{other:?}"),
        }
        let mut vars = base.to_vec();
        vars.push(("SLURM_NODELIST", "n1"));
        match read(&vars) {
            Err(EnvError::Missing { var: "MASTER_PORT", launcher: Launcher::Slurm, .. }) => {}
            other => panic!("{other:?}"),
        }
        let mut no_tasks = vars.clone();
        no_tasks.retain(|(k, _)| *k != "SLURM_NTASKS");
        match read(&no_tasks) {
            Err(EnvError::Missing { var: "SLURM_NTASKS", .. }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn slurm_host_lists_expand_to_their_first_host() {
        for (list, first) in [
            ("node01", "node01"),
            ("node[01-04,07],login1", "node01"),
            ("node[7,3-4]", "node7"),
            ("rack[1-2]-gpu[3,5]", "rack1-gpu3"),
            ("a1,b[2-3]", "a1"),
            ("gpu[007-012]", "gpu007"),
            ("x[1-2]y", "x1y"),
        ] {
            assert_eq!(first_host(list).as_deref(), Some(first), "{list}");
        }
        for bad in ["", "node[", "node[a-b]", "node]1", "node[]"] {
            assert_eq!(first_host(bad), None, "{bad}");
        }
    }
}
