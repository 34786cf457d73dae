# Sourced by the evaluation scripts (strecha.sh, ablation.sh, leave_one_out.sh): turns a
# configuration name into `localizer query` arguments. A name is parts joined by '+':
#   full        the defaults (SCC and DCV with the map's calibrated rules)
#   -STAGE      that stage disabled (scw, scc, multi, cluster, wransac, dcv); a bare STAGE
#               means the same
#   plain       the paper's plain rules for SCC and DCV (--set semantic_rules=plain
#               --set depth_rules=plain); plain-scc or plain-dcv for one of them
#   fast        the fast profile (--profile fast: XFeat, segmentation on a smaller copy)
#   int8        the int8 profile (--profile int8: INT8 variants, a shorter R2D2 pyramid)
#   featuremetric  the featuremetric refinement of the final pose
#               (--set featuremetric_refinement=true)
#   rays / -rays  the keypoint-ray refinement of the final pose on / off
#               (--set keypoint_ray_refinement=true / false)
#   NAME=VALUE  any setting of LocalizerConfig (--set NAME=VALUE), e.g. scw_keep=10
# e.g. "plain+-dcv". Sets the array config_args.
config_to_args() {
  config_args=()
  local part
  IFS='+' read -ra parts <<< "$1"
  for part in "${parts[@]}"; do
    case "$part" in
      full) ;;
      fast) config_args+=(--profile fast) ;;
      int8) config_args+=(--profile int8) ;;
      featuremetric) config_args+=(--set featuremetric_refinement=true) ;;
      rays) config_args+=(--set keypoint_ray_refinement=true) ;;
      -rays) config_args+=(--set keypoint_ray_refinement=false) ;;
      plain) config_args+=(--set semantic_rules=plain --set depth_rules=plain) ;;
      plain-scc) config_args+=(--set semantic_rules=plain) ;;
      plain-dcv) config_args+=(--set depth_rules=plain) ;;
      *=*) config_args+=(--set "$part") ;;
      -*) config_args+=(--disable "${part#-}") ;;
      scw|scc|multi|cluster|wransac|dcv) config_args+=(--disable "$part") ;;
      *) echo "unknown configuration part '$part' in '$1'" >&2; return 2 ;;
    esac
  done
}
